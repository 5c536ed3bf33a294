//! The model's compute threads yield the CPU to request handling.
//!
//! A worker's compute threads keep every core busy while a batch runs. The threads that read
//! bodies, refuse what cannot be served in time and answer from the CAN rule need only a little
//! CPU, but they need it at once: an overloaded service is judged by how fast it says no. So the
//! compute threads run at a lower scheduling priority (a higher nice value): idle cores still go
//! to the model, and a request's handling never waits behind a batch for its time slice.

/// How much nicer than the process the compute threads are (Linux nice values, -20..=19; one
/// step is about 10% of CPU share against a competing thread, so 10 leaves the model about a
/// tenth of a core that request handling also wants).
pub const COMPUTE_NICE_INCREMENT: i32 = 10;

/// Lowers the calling thread's priority by [`COMPUTE_NICE_INCREMENT`] (at most to 19). Raising
/// niceness needs no privilege; where the system refuses anyway, the thread keeps its priority.
pub fn lower_this_thread() {
    #[cfg(target_os = "linux")]
    // SAFETY: plain system calls on the calling thread's own id, and its own errno.
    unsafe {
        let tid = thread_id();
        // getpriority may return -1 as a value: errno tells an error apart.
        *libc::__errno_location() = 0;
        let now = libc::getpriority(libc::PRIO_PROCESS, tid);
        if now == -1 && *libc::__errno_location() != 0 {
            return;
        }
        let target = (now + COMPUTE_NICE_INCREMENT).min(19);
        libc::setpriority(libc::PRIO_PROCESS, tid, target);
    }
}

/// The calling thread's id, which Linux's priority calls take for one thread.
#[cfg(target_os = "linux")]
fn thread_id() -> libc::id_t {
    // SAFETY: gettid takes no arguments and cannot fail.
    unsafe { libc::syscall(libc::SYS_gettid) as libc::id_t }
}

/// The calling thread's nice value (Linux), for checks.
#[cfg(target_os = "linux")]
pub fn this_thread_nice() -> i32 {
    // SAFETY: a plain system call on the calling thread's own id.
    unsafe { libc::getpriority(libc::PRIO_PROCESS, thread_id()) }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    #[test]
    fn only_the_calling_thread_is_lowered() {
        let before = this_thread_nice();
        let lowered = std::thread::spawn(|| {
            lower_this_thread();
            this_thread_nice()
        })
        .join()
        .unwrap();
        assert_eq!(lowered, (before + COMPUTE_NICE_INCREMENT).min(19));
        assert_eq!(this_thread_nice(), before);
    }
}
