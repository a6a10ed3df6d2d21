//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod app;
#[macro_use]
pub mod db;
pub mod fhir;
pub mod fhir_server;
pub mod postgres;
pub mod server;
