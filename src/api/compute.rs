//! Where the long CPU work of a request runs: a pool of one thread per core, at a lower CPU
//! priority than the threads that answer sockets.
//!
//! A calibration or an evaluation can take seconds of CPU. On tokio's blocking pool, each one has
//! a thread of its own, so 24 at once are 24 threads the kernel shares the cores among evenly with
//! the runtime's workers, and a `/healthz` waits behind them (issue 28: p99 37–128 ms on two cores
//! under 24 calibrations). Here they queue for one thread per core instead, and those threads run
//! at `nice` 10: the kernel gives a runnable nice-0 thread about ten times their share, so the
//! workers that parse requests, answer probes and serve streams go first, and the long work uses
//! whatever CPU is left. A queued task whose client has gone (its [`CancelToken`] cancelled by
//! the deadline or a disconnect) stops as soon as it starts, so a queue of abandoned requests
//! drains in microseconds. The Monte Carlo of jobs runs on rayon's global pool, given the same
//! priority by `driftcast serve` ([`lower_this_threads_priority`] as its start handler).
//!
//! [`CancelToken`]: crate::cancel::CancelToken

use std::sync::OnceLock;

/// The `nice` value of the compute threads: well below the default's share of a busy core
/// (weight 110 against 1024 for nice 0), not so low that a loaded machine starves them.
pub const COMPUTE_NICE: i32 = 10;

/// The pool: one thread per available core, each at [`COMPUTE_NICE`].
fn pool() -> &'static rayon::ThreadPool {
    static POOL: OnceLock<rayon::ThreadPool> = OnceLock::new();
    POOL.get_or_init(|| {
        let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("driftcast-compute-{i}"))
            .start_handler(|_| lower_this_threads_priority())
            // rayon aborts the process on a panic in a spawned task without a handler; with
            // one, the task's sender is dropped and its request answers 500 (`run` is None).
            .panic_handler(|_| tracing::error!("a compute task panicked"))
            .build()
            .expect("a thread pool of one thread per core")
    })
}

/// Run `work` on the compute pool and wait for its answer without blocking the runtime; `None`
/// if it panicked.
pub async fn run<R: Send + 'static>(work: impl FnOnce() -> R + Send + 'static) -> Option<R> {
    let (tx, rx) = tokio::sync::oneshot::channel();
    pool().spawn(move || {
        let _ = tx.send(work());
    });
    rx.await.ok()
}

/// Give the calling thread the compute threads' priority (nice [`COMPUTE_NICE`]). Linux applies
/// `setpriority` to one thread when given its id; where it fails (another system, a sandbox
/// that forbids it) the work still runs, at the default priority.
pub fn lower_this_threads_priority() {
    #[cfg(target_os = "linux")]
    // SAFETY: `gettid` and `setpriority` take and return plain integers; on the calling thread's
    // own id they change only that thread's scheduling weight.
    unsafe {
        let tid = libc::gettid();
        if libc::setpriority(libc::PRIO_PROCESS, tid as libc::id_t, COMPUTE_NICE) != 0 {
            tracing::debug!("cannot lower a compute thread's priority; it runs at the default");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn work_runs_on_a_compute_thread_at_the_lower_priority() {
        let (name, nice) = run(|| {
            let name = std::thread::current().name().map(str::to_owned);
            // SAFETY: reads the calling thread's own priority.
            let nice = unsafe { libc::getpriority(libc::PRIO_PROCESS, libc::gettid() as libc::id_t) };
            (name, nice)
        })
        .await
        .unwrap();
        assert!(name.unwrap().starts_with("driftcast-compute-"));
        // The test process may itself run niced: the compute thread is at least as low.
        assert!(nice >= COMPUTE_NICE, "nice {nice}");
    }

    #[tokio::test]
    async fn a_panic_in_the_work_is_none_not_a_hang() {
        assert_eq!(run(|| -> u8 { panic!("boom") }).await, None);
    }
}
