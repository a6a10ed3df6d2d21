//! `glycemic-cds serve`: the HTTP service over the audit log.
//!
//! On start it prints the absolute path of its audit database and whether it created a new
//! one (so a service started from another folder cannot silently make a second database). On
//! first start one API key per role is created and shown once: on standard output, and, with
//! `--keys-file`, written to that file with mode 0600 (only the keys' hashes are stored).
//! SIGINT or SIGTERM stops accepting connections, finishes in-flight requests, and drains the
//! audit writer, which folds SQLite's write-ahead log into the database file (so that a copy of
//! the file alone holds every acknowledged record).
//!
//! Before it opens or creates anything it binds its port and, on SQLite, takes the file's
//! writer lock ([`crate::service::Admin::lock_writer`]): a busy port or a second service on one
//! file is refused with nothing created and no key shown.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;

use crate::advice::AdviceSettings;
use crate::api::{self, AppState, ServiceConfig};
use crate::service::{Engine, Service};

/// What `serve` needs.
#[derive(Debug)]
pub struct ServeOptions {
    /// Address to listen on.
    pub bind: SocketAddr,
    /// Database URL.
    pub database: String,
    /// Extra chart files.
    pub protocols: Option<PathBuf>,
    /// Largest body (bytes).
    pub body_limit_bytes: usize,
    /// Request timeout.
    pub request_timeout: Duration,
    /// Where to write the first start's keys (mode 0600), besides standard output.
    pub keys_file: Option<PathBuf>,
    /// The engine's settings (the controller).
    pub settings: AdviceSettings,
    /// Where the risk settings came from (recorded with every audit record).
    pub risk_provenance: crate::control::Provenance,
    /// Where the ward's prior in `settings` came from (`--prior`; recorded with every audit
    /// record).
    pub prior_provenance: Option<crate::model::PriorProvenance>,
    /// The formula table for FHIR NutritionOrders.
    pub formulas: crate::fhir::Formulas,
    /// CDS Hooks: the client file, the public base URL and the chart (all three or none).
    pub cds: Option<crate::api::CdsConfig>,
    /// HTTPS with these files; plain HTTP without.
    pub tls: Option<crate::api::TlsFiles>,
    /// Requests per minute per key (per replica), if limited.
    pub rate_limit_per_minute: Option<std::num::NonZeroU32>,
    /// Keep new records' content compressed on disk (zstd).
    pub compress_content: bool,
    /// The ward's time zone, for every time a person reads.
    pub zone: crate::local_time::WardZone,
    /// Sign the log's head into a checkpoint file.
    pub signed_heads: Option<SignedHeads>,
}

/// `--signing-key`, `--checkpoints` and `--sign-every-secs`.
#[derive(Debug)]
pub struct SignedHeads {
    /// The key.
    pub signer: crate::signing::HeadSigner,
    /// The checkpoint file.
    pub file: PathBuf,
    /// Between two signed heads.
    pub every: Duration,
}

/// Signs the head now, and says so in the log (the line holds no patient data: a sequence, a
/// hash, a time and a signature); a chain that does not verify is logged as an error.
async fn sign_now(service: &Service) {
    match service.sign_head(time::OffsetDateTime::now_utc()).await {
        Ok(Some(head)) => {
            let line = serde_json::to_string(&head).unwrap_or_default();
            tracing::info!(sequence = head.sequence, signed_head = %line, "signed the audit log's head");
        }
        Ok(None) => {}
        Err(e) => tracing::error!(error = %e, "the audit log's head was not signed"),
    }
}

/// Writes `text` to a new file readable by its owner only.
fn write_private(path: &Path, text: &str) -> anyhow::Result<()> {
    use std::io::Write;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    let mut file = options.open(path).with_context(|| format!("creating the keys file {}", path.display()))?;
    file.write_all(text.as_bytes()).with_context(|| format!("writing the keys file {}", path.display()))?;
    file.sync_all()?;
    Ok(())
}

/// Runs the service until a shutdown signal.
pub async fn run(mut opts: ServeOptions) -> anyhow::Result<()> {
    // Before anything is created or shown: a busy port, then another service on the same file.
    let listener = tokio::net::TcpListener::bind(opts.bind).await.with_context(|| format!("binding {}", opts.bind))?;
    let _writer_lock = crate::service::Admin::lock_writer(&opts.database)?;
    if let Some(cds) = opts.cds.as_mut() {
        cds.clients.fetch_key_sets(&cds.fetcher).await?;
    }
    let charts = super::load_charts(opts.protocols.as_deref())?;
    let tls = match &opts.tls {
        Some(files) => Some(api::load_tls(files).await?),
        None => None,
    };
    let config = ServiceConfig {
        body_limit_bytes: opts.body_limit_bytes,
        request_timeout: opts.request_timeout,
        tls: opts.tls.is_some(),
        rate_limit_per_minute: opts.rate_limit_per_minute,
    };
    let engine = Engine {
        charts,
        settings: opts.settings,
        formulas: opts.formulas.clone(),
        zone: opts.zone.clone(),
        risk_provenance: opts.risk_provenance.clone(),
        prior_provenance: opts.prior_provenance.clone(),
    };
    let (service, writer) = Service::open(&opts.database, engine).await.context("opening the audit database")?;
    service.compress_content(opts.compress_content);
    let signer = match opts.signed_heads.take() {
        Some(SignedHeads { signer, file, every }) => {
            let key = signer.key_id();
            let shown = file.display().to_string();
            service.sign_heads_with(crate::service::HeadSigning::new(signer, file)?);
            println!("signed heads: key {key}, every {} s, to {shown}", every.as_secs());
            let (service, task) = (service.clone(), service.clone());
            let every_tick = tokio::spawn(async move {
                let mut tick = tokio::time::interval(every);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                loop {
                    tick.tick().await;
                    sign_now(&task).await;
                }
            });
            Some((service, every_tick))
        }
        None => None,
    };
    let created = if service.store_created() { "created new" } else { "existing" };
    println!("audit database: {} ({created})", service.store_location());
    let shared = service.store_shared();
    let cds_on = opts.cds.is_some();
    let state = AppState::with_cds(service, config, opts.cds).await.map_err(|e| anyhow::anyhow!("{e}"))?;
    if cds_on {
        println!("CDS Hooks: discovery at /cds-services");
    }
    // PostgreSQL: no first-start keys (two replicas starting at once would both make them);
    // keys are made with `keys create`.
    let shown = if shared { Vec::new() } else { state.bootstrap_keys().await.map_err(|e| anyhow::anyhow!("{e}"))? };
    if !shown.is_empty() {
        let mut text = String::new();
        for (role, key) in &shown {
            text += &format!("{} key: {key}\n", role.as_str());
        }
        if let Some(path) = &opts.keys_file {
            write_private(path, &text)?;
            println!("First start: one API key per role was created and written to {} (mode 0600).", path.display());
        }
        // Standard output, not the log: shown once, to the operator who started the service.
        println!("First start: one API key per role was created. They are shown only now; store them safely.");
        print!("{text}");
    }
    let addr = listener.local_addr()?;
    match tls {
        Some(config) => {
            println!("listening on https://{addr}");
            tracing::info!(%addr, "listening (TLS)");
            api::serve_tls(listener.into_std()?, state, shutdown_signal(), config).await?;
        }
        None => {
            println!("listening on http://{addr}");
            tracing::info!(%addr, "listening");
            api::serve(listener, state, shutdown_signal()).await?;
        }
    }
    tracing::info!("stopped accepting requests; draining the audit writer");
    if let Some((service, every_tick)) = signer {
        every_tick.abort();
        every_tick.await.ok();
        // The last head, once every acknowledged record is in: the next start continues from it.
        sign_now(&service).await;
    }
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
