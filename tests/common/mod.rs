//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod app;
pub mod db;
pub mod fhir;
pub mod fhir_server;
pub mod msg_sim;
pub mod postgres;
pub mod server;
