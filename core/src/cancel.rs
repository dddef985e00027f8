//! Cooperative cancellation of long pure work (calibrations, evaluations).
//!
//! The core never blocks on I/O or timers, so it cannot be interrupted from outside: the
//! service hands a [`CancelToken`] to the work and the work polls it between small pieces
//! (a few thousand model steps, one optimiser evaluation). The caller cancels it when nobody
//! waits for the answer any more (its client went away or its request timed out), and it
//! cancels itself when its deadline, if any, passes. A cancelled computation returns
//! [`Cancelled`] instead of a result.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// A shared flag plus an optional deadline. Clones share the flag.
#[derive(Debug, Clone, Default)]
pub struct CancelToken {
    flag: Arc<AtomicBool>,
    deadline: Option<Instant>,
}

/// The work stopped because its [`CancelToken`] was cancelled (or its deadline passed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the work was cancelled")]
pub struct Cancelled;

/// Steps of model work between two looks at the token: at tens of nanoseconds a step, a few
/// hundred microseconds of work, and the look (an atomic load, a clock read) costs ~30 ns.
pub const CHECK_EVERY_STEPS: usize = 4096;

impl CancelToken {
    /// A token nobody cancels and without a deadline (the CLI, tests).
    pub fn never() -> Self {
        Self::default()
    }

    /// A token that also cancels itself at `deadline`.
    pub fn with_deadline(deadline: Instant) -> Self {
        Self { flag: Arc::default(), deadline: Some(deadline) }
    }

    /// Stop the work holding this token (or a clone) at its next look.
    pub fn cancel(&self) {
        self.flag.store(true, Ordering::Relaxed);
    }

    /// Has it been cancelled, or has its deadline passed?
    pub fn is_cancelled(&self) -> bool {
        if self.flag.load(Ordering::Relaxed) {
            return true;
        }
        if self.deadline.is_some_and(|d| Instant::now() >= d) {
            // Later looks are a load only.
            self.cancel();
            return true;
        }
        false
    }

    /// `Err(Cancelled)` when cancelled: for `?` in the work's loops.
    pub fn check(&self) -> Result<(), Cancelled> {
        if self.is_cancelled() {
            Err(Cancelled)
        } else {
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clones_share_the_flag_and_a_past_deadline_cancels() {
        let token = CancelToken::never();
        let clone = token.clone();
        assert!(!clone.is_cancelled());
        token.cancel();
        assert_eq!(clone.check(), Err(Cancelled));
        let past = CancelToken::with_deadline(Instant::now());
        assert!(past.is_cancelled());
        let future = CancelToken::with_deadline(Instant::now() + std::time::Duration::from_secs(3600));
        assert!(!future.is_cancelled());
    }
}
