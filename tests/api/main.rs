//! One integration-test crate: the real server on port 0, driven through `reqwest`.

mod cli;
mod examples;
mod helpers;
mod jobs;
mod openapi;
mod predictions;
mod problems;
mod restart;
mod schemas;
mod stream;
mod vehicles;
mod ws;
