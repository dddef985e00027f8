//! One integration-test crate: the real server on port 0, driven through `reqwest`.

mod bag;
mod budgets;
mod cli;
mod deploy;
mod examples;
mod failover;
mod helpers;
mod honesty;
mod hostile;
mod jobs;
mod openapi;
mod pg;
mod predictions;
mod problems;
mod replay;
mod restart;
mod schemas;
mod shutdown;
mod sockets;
mod stream;
mod vehicles;
mod web;
mod ws;
