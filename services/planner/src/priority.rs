//! Planning yields the CPU to the control loop. The embedded LLM computes on the same
//! cores as the loop; a thread that plans runs at a lower scheduling priority (a higher
//! nice value), so when both want a core the step goes first and the plan waits. Plans
//! are off the loop by design, so a plan that arrives a little later changes nothing a
//! step waits for.

/// The variable that sets the nice value of planning threads (0 to 19; 0 leaves them
/// at the loop's priority).
pub const NICE_VAR: &str = "SAGENAV__PLANNER__NICE";
/// The nice value planning threads run at unless [`NICE_VAR`] says otherwise.
pub const DEFAULT_NICE: i32 = 10;

/// The nice value [`NICE_VAR`] asks for, [`DEFAULT_NICE`] when unset.
pub fn configured_nice() -> Result<i32, String> {
    match std::env::var(NICE_VAR) {
        Err(_) => Ok(DEFAULT_NICE),
        Ok(v) => match v.trim().parse::<i32>() {
            Ok(n) if (0..=19).contains(&n) => Ok(n),
            _ => Err(format!("{NICE_VAR} must be a whole number from 0 to 19, got {v:?}")),
        },
    }
}

/// Lowers the calling thread (only it, not the process) to the configured nice value.
/// Called at the start of every thread that plans. A bad [`NICE_VAR`] is logged and the
/// default used; a failed system call is logged and changes nothing else.
pub fn yield_to_loop() {
    let nice = configured_nice().unwrap_or_else(|e| {
        tracing::warn!("{e}; using {DEFAULT_NICE}");
        DEFAULT_NICE
    });
    if nice > 0 {
        if let Err(e) = set_thread_nice(nice) {
            tracing::warn!("could not lower the planning thread's priority: {e}");
        }
    }
}

/// The calling thread's nice value.
#[allow(unsafe_code)]
pub fn thread_nice() -> std::io::Result<i32> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: getpriority reads the scheduling attribute of the thread `gettid` names.
        unsafe {
            let tid = libc::syscall(libc::SYS_gettid) as libc::id_t;
            *libc::__errno_location() = 0;
            let n = libc::getpriority(libc::PRIO_PROCESS, tid);
            if n == -1 && *libc::__errno_location() != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(n)
        }
    }
    #[cfg(not(target_os = "linux"))]
    Ok(0)
}

#[allow(unsafe_code)]
fn set_thread_nice(nice: i32) -> std::io::Result<()> {
    #[cfg(target_os = "linux")]
    {
        // On Linux a thread id names one thread for setpriority: the others keep theirs.
        // SAFETY: setpriority changes only the scheduling attribute of the thread named.
        let r = unsafe { libc::setpriority(libc::PRIO_PROCESS, libc::syscall(libc::SYS_gettid) as libc::id_t, nice) };
        if r != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = nice;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_planning_thread_runs_at_the_configured_nice_and_the_others_keep_theirs() {
        let before = thread_nice().unwrap();
        let planning = std::thread::spawn(|| {
            yield_to_loop();
            thread_nice().unwrap()
        })
        .join()
        .unwrap();
        let expected = configured_nice().unwrap();
        if cfg!(target_os = "linux") && before < expected {
            assert_eq!(planning, expected, "the planning thread");
        }
        assert_eq!(thread_nice().unwrap(), before, "the thread that spawned it");
    }
}
