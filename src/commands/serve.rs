//! `glycemic-cds serve`: the HTTP service over the SQLite audit log.
//!
//! On first start the database is created and migrated, and one API key per role is created
//! and printed to standard output once (only their hashes are stored). SIGINT or SIGTERM stops
//! accepting connections, finishes in-flight requests, and drains the audit writer.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;

use crate::advice::AdviceSettings;
use crate::api::{self, AppState, ServiceConfig};
use crate::store::Store;

/// What `serve` needs.
#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Address to listen on.
    pub bind: SocketAddr,
    /// SQLite URL.
    pub database: String,
    /// Extra chart files.
    pub protocols: Option<PathBuf>,
    /// Largest body (bytes).
    pub body_limit_bytes: usize,
    /// Request timeout.
    pub request_timeout: Duration,
}

/// Runs the service until a shutdown signal.
pub async fn run(opts: ServeOptions) -> anyhow::Result<()> {
    let charts = super::load_charts(opts.protocols.as_deref())?;
    let (store, writer) = Store::open(&opts.database).await.with_context(|| "opening the audit database")?;
    let config = ServiceConfig { body_limit_bytes: opts.body_limit_bytes, request_timeout: opts.request_timeout };
    let state =
        AppState::new(store, charts, AdviceSettings::default(), config).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    let shown = state.bootstrap_keys().await.map_err(|e| anyhow::anyhow!("{e}"))?;
    if !shown.is_empty() {
        // Standard output, not the log: shown once, to the operator who started the service.
        println!("First start: one API key per role was created. They are shown only now; store them safely.");
        for (role, key) in &shown {
            println!("{} key: {key}", role.as_str());
        }
    }
    let listener = tokio::net::TcpListener::bind(opts.bind).await.with_context(|| format!("binding {}", opts.bind))?;
    let addr = listener.local_addr()?;
    println!("listening on http://{addr}");
    tracing::info!(%addr, "listening");
    api::serve(listener, state, shutdown_signal()).await?;
    tracing::info!("stopped accepting requests; draining the audit writer");
    // Every store clone is dropped with the router: the writer commits what is queued and ends.
    writer.await.ok();
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            s.recv().await;
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = term => {},
    }
}
