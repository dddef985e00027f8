//! One integration-test crate: the real server on port 0, driven through `reqwest`.

mod helpers;
mod predictions;
mod problems;
mod stream;
mod vehicles;
mod ws;
