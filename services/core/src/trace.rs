//! The trace id that follows one episode's calls across the services. The thread that
//! runs an episode (or computes its plan) holds the id; every gRPC client sends it as
//! the [`HEADER`] metadata, and every server logs its calls inside a span carrying it,
//! so `grep ep-42` over the services' logs finds the episode's calls everywhere.

use std::cell::RefCell;
use std::sync::Arc;

/// The gRPC metadata key.
pub const HEADER: &str = "x-sagenav-trace-id";

thread_local! {
    static CURRENT: RefCell<Option<Arc<str>>> = const { RefCell::new(None) };
}

/// The id this thread is working under, if any.
pub fn current() -> Option<Arc<str>> {
    CURRENT.with(|c| c.borrow().clone())
}

/// Works under `id` until the guard drops (then the previous id is back).
pub fn enter(id: Option<Arc<str>>) -> Guard {
    Guard(CURRENT.with(|c| c.replace(id)))
}

/// Restores the previous trace id on drop.
pub struct Guard(Option<Arc<str>>);

impl Drop for Guard {
    fn drop(&mut self) {
        let prev = self.0.take();
        CURRENT.with(|c| *c.borrow_mut() = prev);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn guards_nest_and_restore() {
        assert_eq!(current(), None);
        let outer = enter(Some("ep-1".into()));
        {
            let _inner = enter(Some("ep-2".into()));
            assert_eq!(current().as_deref(), Some("ep-2"));
        }
        assert_eq!(current().as_deref(), Some("ep-1"));
        drop(outer);
        assert_eq!(current(), None);
        // Other threads have their own.
        let _g = enter(Some("ep-3".into()));
        assert_eq!(std::thread::spawn(current).join().unwrap(), None);
    }
}
