//! Client-side balancing for stateful services. A gRPC channel balances by connection,
//! so one long-lived channel would pin every episode to one replica; and simulator and
//! policy sessions live on the replica that opened them, so balancing per request would
//! break them. [`Replicas`] therefore resolves a service's name afresh at the start of
//! each episode (compose and Kubernetes headless services answer with one address per
//! replica) and hands out the addresses in turn: one replica per episode, spread evenly,
//! and a replica that is gone drops out of the rotation as soon as DNS stops naming it.

use std::net::{SocketAddr, ToSocketAddrs};
use std::sync::atomic::{AtomicUsize, Ordering};

use domain::ServiceError;

/// The replicas behind one `grpc://name:port`.
#[derive(Debug)]
pub struct Replicas {
    /// What the user gave, for messages.
    addr: String,
    /// `name:port`, as the resolver takes it.
    host_port: String,
    next: AtomicUsize,
}

impl Replicas {
    /// `addr` is `grpc://host:port` (or `http://host:port`, or bare `host:port`); `what`
    /// names the service in errors.
    pub fn new(addr: &str, what: &str) -> Result<Replicas, ServiceError> {
        let host_port = addr.trim_start_matches("grpc://").trim_start_matches("http://").trim_end_matches('/').to_string();
        let ok = host_port.rsplit_once(':').is_some_and(|(h, p)| !h.is_empty() && p.parse::<u16>().is_ok());
        if !ok {
            return Err(ServiceError::invalid(what, format!("{addr:?} is not grpc://HOST:PORT")));
        }
        Ok(Replicas { addr: addr.to_string(), host_port, next: AtomicUsize::new(0) })
    }

    /// Every address the name resolves to now, sorted so that the rotation is stable.
    pub fn resolve(&self) -> Result<Vec<SocketAddr>, ServiceError> {
        let mut all: Vec<SocketAddr> = self.host_port.to_socket_addrs().map_err(|e| ServiceError::Unavailable(format!("resolving {}: {e}", self.addr)))?.collect();
        all.sort();
        all.dedup();
        if all.is_empty() {
            return Err(ServiceError::Unavailable(format!("{} resolves to no address", self.addr)));
        }
        Ok(all)
    }

    /// The replica for the next episode, in turn (blocking: it resolves the name).
    pub fn pick(&self) -> Result<SocketAddr, ServiceError> {
        let all = self.resolve()?;
        Ok(all[self.next.fetch_add(1, Ordering::Relaxed) % all.len()])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turns_go_round_the_resolved_addresses() {
        let r = Replicas::new("grpc://127.0.0.1:7", "sim").unwrap();
        assert_eq!(r.pick().unwrap(), "127.0.0.1:7".parse().unwrap());
        assert_eq!(r.pick().unwrap(), "127.0.0.1:7".parse().unwrap());
        // "localhost" may name both 127.0.0.1 and ::1: each in turn, then round again.
        let l = Replicas::new("localhost:9", "sim").unwrap();
        let all = l.resolve().unwrap();
        let picks: Vec<_> = (0..2 * all.len()).map(|_| l.pick().unwrap()).collect();
        assert_eq!(&picks[..all.len()], &all[..]);
        assert_eq!(&picks[all.len()..], &all[..]);
    }

    #[test]
    fn a_balanced_policy_client_takes_its_turn_when_it_first_acts_not_when_made() {
        let r = std::sync::Arc::new(Replicas::new("grpc://127.0.0.1:1", "policy").unwrap());
        let mut p = crate::remote::RemotePolicy::balanced(r.clone(), std::time::Duration::from_millis(200));
        let _checked = crate::remote::RemotePolicy::balanced(r.clone(), std::time::Duration::from_millis(200));
        assert_eq!(p.addr(), "", "no replica picked by making it");
        assert_eq!(r.next.load(Ordering::Relaxed), 0, "making clients takes no turn");
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
        let e = rt.block_on(p.info()).unwrap_err().to_string();
        assert_eq!(p.addr(), "http://127.0.0.1:1");
        assert_eq!(r.next.load(Ordering::Relaxed), 1);
        assert!(e.contains("policy at http://127.0.0.1:1"), "{e}");
    }

    #[test]
    fn malformed_addresses_name_the_field() {
        for bad in ["grpc://nohost", "grpc://:80", "grpc://h:port", ""] {
            let e = Replicas::new(bad, "simulator").unwrap_err().to_string();
            assert!(e.contains("simulator"), "{bad:?}: {e}");
        }
    }
}
