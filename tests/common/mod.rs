//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod app;
pub mod msg_sim;
pub mod server;
