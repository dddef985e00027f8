//! One integration-test crate: the real server on port 0, driven through `reqwest`.

mod deploy;
mod helpers;
mod hostile;
mod jobs;
mod predictions;
mod problems;
mod restart;
mod shutdown;
