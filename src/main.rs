//! The `glycemic-cds` binary: parse the command line, set up tracing, call the library.

use std::io::{BufReader, BufWriter};
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Parser, Subcommand, ValueEnum};
use glycemic_cds::advice::AdviceSettings;
use glycemic_cds::commands;
use glycemic_cds::service::Engine;

/// The environment variables read by hand (not through a flag), for `--help`.
const READ_BY_HAND: [(&str, &str, &str); 2] = [
    (
        "GLYCEMIC_CDS_LOG",
        "log filter (tracing's EnvFilter syntax), default info; logs go to standard error as JSON",
        "all",
    ),
    (
        "GLYCEMIC_CDS_DATABASE_PASSWORD_FILE",
        "file holding the PostgreSQL password, put into the database URL",
        "the commands with --database",
    ),
];

/// The `--help` text on the environment: every flag's variable from the flags' own definitions
/// (the first sentence of its help, the most common one when commands word it differently, and
/// the commands that read it), then the variables read by hand.
fn environment_help(cli: &clap::Command) -> String {
    type Vars = std::collections::BTreeMap<String, Vec<(String, String)>>;
    fn first_sentence(help: &str) -> &str {
        let cut = help
            .match_indices(". ")
            .map(|(k, _)| k)
            .find(|&k| help[k + 2..].chars().next().is_some_and(|c| c.is_uppercase() || c == '`'));
        cut.map_or(help, |k| &help[..k]).trim_end_matches('.')
    }
    fn walk(cmd: &clap::Command, path: &str, out: &mut Vars) {
        for sub in cmd.get_subcommands() {
            let name = if path.is_empty() { sub.get_name().to_string() } else { format!("{path} {}", sub.get_name()) };
            for arg in sub.get_arguments() {
                let Some(env) = arg.get_env() else { continue };
                let help = arg.get_help().map(|h| h.to_string()).unwrap_or_default();
                let entry = out.entry(env.to_string_lossy().into_owned()).or_default();
                entry.push((first_sentence(&help).to_string(), name.clone()));
            }
            walk(sub, &name, out);
        }
    }
    let mut vars = Vars::new();
    walk(cli, "", &mut vars);
    let mut out = String::from("Environment variables (each flag's own is shown beside it):\n");
    let rows = vars
        .into_iter()
        .map(|(name, uses)| {
            let count = |h: &str| uses.iter().filter(|(x, _)| x == h).count();
            let help = uses.iter().map(|(h, _)| h).max_by_key(|h| count(h)).cloned().unwrap_or_default();
            let commands: Vec<&str> = uses.iter().map(|(_, c)| c.as_str()).collect();
            (name, help, commands.join(", "))
        })
        .chain(READ_BY_HAND.iter().map(|(n, h, c)| (n.to_string(), h.to_string(), c.to_string())));
    for (name, help, commands) in rows {
        out += &format!("  {name:<36} {help} ({commands})\n");
    }
    out
}

/// The controller that chooses the model's rate.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum ControllerArg {
    /// The paper's LQG: aims at the top of the target range, capped at 25 U/h.
    Paper,
    /// The paper's LQG aimed at mid-range inside hypoglycaemia-risk bounds, with its own next
    /// check (the default).
    RiskBounded,
}

impl ControllerArg {
    fn controller(
        self,
        weights: glycemic_cds::control::LqrWeights,
        risk: glycemic_cds::control::RiskSettings,
    ) -> glycemic_cds::control::Controller {
        use glycemic_cds::control::Controller;
        match self {
            ControllerArg::Paper => Controller::Paper { weights },
            ControllerArg::RiskBounded => Controller::RiskBounded { weights, risk },
        }
    }

    fn settings(self, risk: glycemic_cds::control::RiskSettings) -> AdviceSettings {
        AdviceSettings { controller: self.controller(Default::default(), risk), ..AdviceSettings::default() }
    }
}

/// Which rules hold the model's rate (`simulate` and `evaluate`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum EnvelopeArg {
    /// Every clinical rule: falls, recent lows, nutrition cuts, the chart's safety actions,
    /// a jump of the latest reading (the default, and the service's only envelope).
    Clinical,
    /// The paper's envelope alone (cap, rounding, hypoglycaemia guard): reproduces its tables.
    Paper,
}

impl EnvelopeArg {
    fn rules(self) -> glycemic_cds::control::RuleSet {
        match self {
            EnvelopeArg::Clinical => glycemic_cds::control::RuleSet::Clinical,
            EnvelopeArg::Paper => glycemic_cds::control::RuleSet::Paper,
        }
    }
}

/// The rules that hold the model's rate, for the experiments.
#[derive(clap::Args, Debug, Clone)]
struct EnvelopeChoice {
    /// The envelope: `clinical` (every rule of the clinical-safety spec) or `paper` (the
    /// paper's cap, rounding and hypoglycaemia guard, which reproduce its tables).
    #[arg(long, value_enum, default_value = "clinical")]
    envelope: EnvelopeArg,
    /// For experiments: clinical rules left out of the envelope, by guard code, comma-separated
    /// (what each rule costs, measured by leaving it out).
    #[arg(long, value_delimiter = ',')]
    envelope_without: Vec<String>,
    /// For experiments: the falls (mg/dL per hour) at which the model holds the drip, with BG
    /// below 140, 140-199 and 200 or above (default 25,50,75).
    #[arg(long, value_delimiter = ',')]
    fall_hold: Vec<f64>,
    /// For experiments: a fall of at most this (mg/dL per hour) does not count as one (the
    /// default 10; 0 is S1 as written).
    #[arg(long, default_value_t = 10.0)]
    fall_counts_from: f64,
    /// For experiments: in a fall that is not held, the model may go as high as the chart's
    /// own rate.
    #[arg(long)]
    fall_up_to_chart: bool,
    /// Which changes of basal glucose within the window the fit follows: `rise` (the
    /// default), `both`, or `off` (one basal glucose for the whole window, as the paper).
    #[arg(long, value_enum, default_value = "rise")]
    follow_change: FollowChangeArg,
}

/// `--follow-change`.
#[derive(clap::ValueEnum, Debug, Clone, Copy)]
enum FollowChangeArg {
    /// One basal glucose for the window.
    Off,
    /// A rise of basal glucose is followed.
    Rise,
    /// Rises and falls.
    Both,
}

impl FollowChangeArg {
    fn follow(self) -> glycemic_cds::model::FollowChange {
        match self {
            FollowChangeArg::Off => glycemic_cds::model::FollowChange::Off,
            FollowChangeArg::Rise => glycemic_cds::model::FollowChange::Rise,
            FollowChangeArg::Both => glycemic_cds::model::FollowChange::Both,
        }
    }
}

impl EnvelopeChoice {
    fn envelope(&self) -> anyhow::Result<glycemic_cds::control::Envelope> {
        let codes: Vec<&str> = self.envelope_without.iter().map(String::as_str).collect();
        let without =
            glycemic_cds::control::RuleMask::of(&codes).map_err(|e| anyhow::anyhow!("--envelope-without: {e}"))?;
        let mut fall_hold = glycemic_cds::control::FallHold::default();
        anyhow::ensure!(
            matches!(self.fall_hold.len(), 0 | 3),
            "--fall-hold takes three falls: below 140, 140-199, 200 and above"
        );
        if let [a, b, c] = self.fall_hold[..] {
            anyhow::ensure!([a, b, c].iter().all(|x| *x > 0.0), "--fall-hold: three positive falls in mg/dL per hour");
            fall_hold = glycemic_cds::control::FallHold {
                below_140_mg_dl_per_h: a,
                from_140_mg_dl_per_h: b,
                from_200_mg_dl_per_h: c,
                ..fall_hold
            };
        }
        anyhow::ensure!(self.fall_counts_from >= 0.0, "--fall-counts-from must be 0 or more");
        fall_hold.counts_from_mg_dl_per_h = self.fall_counts_from;
        fall_hold.up_to_chart = self.fall_up_to_chart;
        Ok(glycemic_cds::control::Envelope { rules: self.envelope.rules(), without, fall_hold, ..Default::default() })
    }
}

/// Clinical decision support for ICU glucose management: MSG model + capped LQG insulin advice,
/// next to the flow-chart protocol.
#[derive(Parser)]
#[command(name = "glycemic-cds", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

const DEFAULT_DATABASE: &str = "sqlite://glycemic-cds.db";

/// The audit database, for every command that opens it.
#[derive(clap::Args, Debug, Clone)]
struct DatabaseArgs {
    /// Audit database URL: sqlite://PATH (relative to the working directory) or
    /// postgres://USER@HOST/DB (the service's).
    #[arg(long, env = "GLYCEMIC_CDS_DATABASE", default_value = DEFAULT_DATABASE)]
    database: String,
}

impl DatabaseArgs {
    /// The URL with the password file's password put in.
    fn url(&self) -> anyhow::Result<String> {
        with_password(&self.database)
    }
}

/// What the engine is set up with, for every command that advises.
#[derive(clap::Args, Debug, Clone)]
struct EngineArgs {
    /// Directory of extra chart files (*.toml) to load beside A and B.
    #[arg(long, env = "GLYCEMIC_CDS_PROTOCOLS")]
    protocols: Option<PathBuf>,
    /// Risk settings file written by `calibrate`: the risk-bounded controller's settings (the
    /// drift omega and the bounds) with their provenance. Default: the shipped ones.
    #[arg(long, env = "GLYCEMIC_CDS_RISK_SETTINGS")]
    risk_settings: Option<PathBuf>,
    /// The fit's prior. A ward's prior, a file written by `prior`: every controller's fits
    /// become maximum a posteriori, and the model advises from 4 h and 3 BG values on (12 h and
    /// 6 without). `none`: the paper's maximum-likelihood fit. Default: the shipped population
    /// prior (priors/population.json) for the risk-bounded controller's fits, the envelope's
    /// limits unchanged; `--controller paper` keeps the paper's fit.
    #[arg(long, env = "GLYCEMIC_CDS_PRIOR", value_name = "FILE|none")]
    prior: Option<commands::PriorArg>,
}

impl EngineArgs {
    fn charts(&self) -> anyhow::Result<glycemic_cds::protocol::Charts> {
        commands::load_charts(self.protocols.as_deref())
    }

    fn risk(&self) -> anyhow::Result<(glycemic_cds::control::RiskSettings, glycemic_cds::control::Provenance)> {
        commands::load_risk_settings(self.risk_settings.as_deref())
    }

    fn prior(&self) -> anyhow::Result<Option<glycemic_cds::advice::PriorInUse>> {
        commands::load_prior(self.prior.as_ref())
    }

    /// `settings` with the prior `--prior` asks for, where it applies to their controller; and
    /// its provenance then.
    fn with_prior(
        &self,
        settings: glycemic_cds::advice::AdviceSettings,
    ) -> anyhow::Result<(glycemic_cds::advice::AdviceSettings, Option<glycemic_cds::model::PriorProvenance>)> {
        Ok(match self.prior()? {
            Some(p) if p.applies_to(settings.controller.kind()) => (p.apply(settings), Some(p.provenance)),
            _ => (settings, None),
        })
    }
}

/// The worker threads of the batch commands.
#[derive(clap::Args, Debug, Clone)]
struct ThreadsArgs {
    /// Worker threads (default: one per core).
    #[arg(long, env = "GLYCEMIC_CDS_THREADS")]
    threads: Option<usize>,
}

impl ThreadsArgs {
    fn start(&self) -> anyhow::Result<()> {
        if let Some(n) = self.threads {
            rayon::ThreadPoolBuilder::new().num_threads(n).build_global().context("starting the thread pool")?;
        }
        Ok(())
    }
}

/// The one controller of a command that advises.
#[derive(clap::Args, Debug, Clone)]
struct ControllerChoice {
    /// The controller that chooses the model's rate.
    #[arg(long, value_enum, env = "GLYCEMIC_CDS_CONTROLLER", default_value = "risk-bounded")]
    controller: ControllerArg,
}

/// The formula table for FHIR input.
#[derive(clap::Args, Debug, Clone)]
struct FormulasArgs {
    /// Formula table (TOML) for the carbohydrate content of FHIR NutritionOrders.
    #[arg(long, env = "GLYCEMIC_CDS_FORMULAS")]
    formulas: Option<PathBuf>,
}

impl FormulasArgs {
    fn load(&self) -> anyhow::Result<glycemic_cds::fhir::Formulas> {
        Ok(match &self.formulas {
            Some(p) => glycemic_cds::fhir::Formulas::load(p)?,
            None => glycemic_cds::fhir::Formulas::default(),
        })
    }
}

/// Everything `serve` is configured with: one place for the service's flags and their
/// environment variables.
#[derive(clap::Args, Debug, Clone)]
struct ServeConfig {
    /// Address to listen on.
    #[arg(long, env = "GLYCEMIC_CDS_BIND", default_value = "127.0.0.1:8080")]
    bind: std::net::SocketAddr,
    #[command(flatten)]
    database: DatabaseArgs,
    #[command(flatten)]
    engine: EngineArgs,
    /// Largest request body, bytes.
    #[arg(long, env = "GLYCEMIC_CDS_BODY_LIMIT_BYTES", default_value_t = 2 * 1024 * 1024)]
    body_limit_bytes: usize,
    /// Request timeout, seconds.
    #[arg(long, env = "GLYCEMIC_CDS_REQUEST_TIMEOUT_SECS", default_value_t = 10)]
    request_timeout_secs: u64,
    /// Also write the first start's keys to this new file, readable by its owner only.
    #[arg(long, env = "GLYCEMIC_CDS_KEYS_FILE")]
    keys_file: Option<PathBuf>,
    #[command(flatten)]
    controller: ControllerChoice,
    #[command(flatten)]
    formulas: FormulasArgs,
    /// CDS Hooks client file (JSON: each client's iss and JWKS); without it the CDS
    /// endpoints answer 404. Needs --public-url.
    #[arg(long, env = "GLYCEMIC_CDS_CDS_CLIENTS", requires = "public_url")]
    cds_clients: Option<PathBuf>,
    /// The service's public base URL, e.g. https://cds.example.org (the JWT's aud is this
    /// plus the path called).
    #[arg(long, env = "GLYCEMIC_CDS_PUBLIC_URL")]
    public_url: Option<String>,
    /// The chart the CDS advice is given beside.
    #[arg(long, env = "GLYCEMIC_CDS_CDS_PROTOCOL", default_value = "A")]
    cds_protocol: String,
    /// Allow plain-HTTP FHIR servers for missing prefetch (for tests on loopback only).
    #[arg(long)]
    allow_http_fhir: bool,
    /// Serve HTTPS with this certificate chain (PEM); plain HTTP without (then put the
    /// service behind a TLS proxy).
    #[arg(long, env = "GLYCEMIC_CDS_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, env = "GLYCEMIC_CDS_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// Requests per minute allowed to each key, with bursts of a tenth of it; over it the
    /// answer is 429 with Retry-After. Counted per replica (limits add up across replicas).
    /// Default: no limit.
    #[arg(long, env = "GLYCEMIC_CDS_RATE_LIMIT_PER_MINUTE")]
    rate_limit_per_minute: Option<std::num::NonZeroU32>,
    /// The ward's time zone (an IANA name such as America/Chicago): every time a person
    /// reads (cards, pages, the picture) is on this clock. Default: the machine's.
    #[arg(long, env = "GLYCEMIC_CDS_TIME_ZONE")]
    time_zone: Option<String>,
    /// Sign the audit log's head with this Ed25519 key (`keys signing-key`; mode 0600) every
    /// --sign-every seconds and at a clean stop, after verifying the chain to it, and append it
    /// to --checkpoints. Needs --checkpoints.
    #[arg(long, env = "GLYCEMIC_CDS_SIGNING_KEY", requires = "checkpoints")]
    signing_key: Option<PathBuf>,
    /// The checkpoint file the signed heads are appended to: keep it on another volume or
    /// host, or ship its lines (also logged) to the hospital's log system. Needs --signing-key.
    #[arg(long, env = "GLYCEMIC_CDS_CHECKPOINTS", requires = "signing_key")]
    checkpoints: Option<PathBuf>,
    /// Seconds between two signed heads.
    #[arg(long, env = "GLYCEMIC_CDS_SIGN_EVERY_SECS", default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..))]
    sign_every_secs: u64,
    /// Keep each new record's content compressed on disk (zstd level 1): a SQLite log takes
    /// about a third fewer bytes a record, at the same REST throughput (README, "Running it in
    /// a hospital"). The chain's hash stays over the uncompressed text, and every reader, export
    /// and verify sees that text; records already stored stay as they are. `false` keeps the
    /// text readable by SQL tools (`SELECT content`).
    #[arg(long, env = "GLYCEMIC_CDS_COMPRESS_CONTENT", default_value_t = true, action = clap::ArgAction::Set, value_name = "true|false")]
    compress_content: bool,
}

impl ServeConfig {
    /// The service's options: files read, the database URL completed, the zone resolved.
    fn options(self) -> anyhow::Result<commands::serve::ServeOptions> {
        let cds = match (self.cds_clients, self.public_url) {
            (Some(path), Some(public_url)) => Some(glycemic_cds::api::CdsConfig {
                clients: glycemic_cds::cds::auth::Clients::load(&path)?,
                public_url,
                protocol: self.cds_protocol,
                fetcher: glycemic_cds::cds::fetch::Fetcher::new(self.allow_http_fhir),
            }),
            _ => None,
        };
        let (risk, risk_provenance) = self.engine.risk()?;
        let (settings, prior_provenance) = self.engine.with_prior(self.controller.controller.settings(risk))?;
        Ok(commands::serve::ServeOptions {
            cds,
            settings,
            risk_provenance,
            prior_provenance,
            formulas: self.formulas.load()?,
            bind: self.bind,
            database: self.database.url()?,
            protocols: self.engine.protocols,
            body_limit_bytes: self.body_limit_bytes,
            request_timeout: std::time::Duration::from_secs(self.request_timeout_secs),
            keys_file: self.keys_file,
            tls: self.tls_cert.zip(self.tls_key).map(|(cert, key)| glycemic_cds::api::TlsFiles { cert, key }),
            rate_limit_per_minute: self.rate_limit_per_minute,
            compress_content: self.compress_content,
            signed_heads: match (self.signing_key, self.checkpoints) {
                (Some(key), Some(file)) => Some(commands::serve::SignedHeads {
                    signer: glycemic_cds::signing::HeadSigner::read(&key)?,
                    file,
                    every: std::time::Duration::from_secs(self.sign_every_secs),
                }),
                _ => None,
            },
            zone: match self.time_zone {
                Some(name) => glycemic_cds::local_time::WardZone::named(&name)?,
                None => glycemic_cds::local_time::WardZone::system(),
            },
        })
    }
}

#[derive(Subcommand)]
enum KeysAction {
    /// Create a key for a role; it is printed once, and only its hash is stored.
    Create {
        /// The key's role: integration, clinician or auditor.
        #[arg(long)]
        role: glycemic_cds::keys::Role,
        /// The person the key is for ("RN J. Smith"): their sessions, feedback and page views
        /// carry this label. Prefer one key per person to shared role keys.
        #[arg(long)]
        user: Option<String>,
        /// How long the key works: 90d, 12h or 30m (default: until revoked).
        #[arg(long)]
        expires_in: Option<String>,
        #[command(flatten)]
        database: DatabaseArgs,
    },
    /// List the keys: id, role, user label, creation, expiry and revocation (never the keys).
    List {
        #[command(flatten)]
        database: DatabaseArgs,
    },
    /// Revoke a key by its id: refused by every replica within a second, its sessions ended.
    Revoke {
        /// The key's id (`keys list`).
        id: String,
        #[command(flatten)]
        database: DatabaseArgs,
    },
    /// Make the Ed25519 key that signs the audit log's heads (`serve --signing-key`): FILE
    /// (mode 0600; keep it readable by the service only) and its public half FILE.pub (give it
    /// to the auditors).
    SigningKey {
        /// The key file to write (never overwritten).
        #[arg(long = "output", visible_alias = "out")]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum AuditAction {
    /// Write every record with its hash to a JSON Lines file, for verifying offline.
    Export {
        /// The file to write (refused when it exists, unless --force).
        #[arg(long = "output", visible_alias = "out")]
        out: PathBuf,
        /// Overwrite --output when it exists.
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        database: DatabaseArgs,
    },
    /// Recompute the chain of an export (--file) or of the database, without the server; exit 1
    /// when it does not hold.
    Verify {
        /// An export written by `audit export`; without it the database is read.
        #[arg(long = "input", visible_alias = "file")]
        file: Option<PathBuf>,
        /// A checkpoint kept earlier (`audit checkpoint`): the log must still hold that record
        /// with that hash (finds a log whose newest records were cut off).
        #[arg(long)]
        expect_head: Option<glycemic_cds::commands::audit::Checkpoint>,
        /// The checkpoint file of signed heads (`serve --checkpoints`): every head must be on
        /// the chain, and the log may not end before the last one. Needs --public-key.
        #[arg(long, requires = "public_key")]
        checkpoints: Option<PathBuf>,
        /// The public key that signed the heads (FILE.pub of `keys signing-key`).
        #[arg(long, requires = "checkpoints")]
        public_key: Option<PathBuf>,
        /// The database (read when no --file is given).
        #[command(flatten)]
        database: DatabaseArgs,
    },
    /// Print the head of the verified chain as SEQ:HASH, to keep somewhere else; with
    /// --sign-key, the signed head as a checkpoint file's line (appended to --checkpoints).
    Checkpoint {
        /// Sign the head with this key (`keys signing-key`).
        #[arg(long)]
        sign_key: Option<PathBuf>,
        /// Append the signed head to this checkpoint file. Needs --sign-key.
        #[arg(long, requires = "sign_key")]
        checkpoints: Option<PathBuf>,
        #[command(flatten)]
        database: DatabaseArgs,
    },
}

#[derive(Subcommand)]
enum Command {
    /// Create or update the database schema (PostgreSQL; run it as the role that owns the
    /// tables). SQLite databases are migrated by `serve` itself.
    Migrate {
        /// Database URL: postgres://OWNER@HOST/DB (sqlite://PATH also works).
        #[arg(long, env = "GLYCEMIC_CDS_DATABASE")]
        database: String,
    },
    /// Export, verify and checkpoint the audit log.
    Audit {
        #[command(subcommand)]
        action: AuditAction,
    },
    /// Manage API keys.
    Keys {
        #[command(subcommand)]
        action: KeysAction,
    },
    /// Generate a synthetic ward (ICUMM patients under a chart with realistic lapses) as CSV.
    Cohort {
        /// Patients.
        #[arg(long, default_value_t = 30)]
        patients: usize,
        /// Seed: the same seed gives the same file.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output CSV file.
        #[arg(long = "output", visible_alias = "out", default_value = "out/cohort/ward.csv")]
        out: PathBuf,
    },
    /// The retrospective evaluation of a dataset (CSV, or JSON Lines for .jsonl).
    Evaluate {
        /// The data file.
        #[arg(long = "input", visible_alias = "data")]
        data: PathBuf,
        /// Output folder.
        #[arg(long = "output", visible_alias = "out", default_value = "out/evaluate")]
        out: PathBuf,
        #[command(flatten)]
        engine: EngineArgs,
        #[command(flatten)]
        threads: ThreadsArgs,
        /// The controller (`I_lqg` is always the paper's rate; the risk-bounded controller adds
        /// its own column).
        #[command(flatten)]
        controller: ControllerChoice,
        #[command(flatten)]
        envelope: EnvelopeChoice,
    },
    /// The in-silico trial: virtual ICU patients under each chart and under the controller.
    Simulate {
        /// Virtual patients.
        #[arg(long, default_value_t = 200)]
        patients: usize,
        /// Input schedules (groups of patients sharing nutrition and training insulin).
        #[arg(long, default_value_t = 20)]
        groups: usize,
        /// Master seed: the same seed gives the same files.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output folder.
        #[arg(long = "output", visible_alias = "out", default_value = "out/simulate")]
        out: PathBuf,
        /// Charts to compare, by id, comma-separated.
        #[arg(long, default_value = "A,B", value_delimiter = ',')]
        charts: Vec<String>,
        /// Meter noise, coefficient of variation (0 = exact meter, as in the paper).
        #[arg(long, default_value_t = 0.0)]
        meter_cv: f64,
        /// Relative daily swing of insulin sensitivity (0 = constant, as in the paper).
        #[arg(long, default_value_t = 0.0)]
        si_drift: f64,
        /// A counter-regulatory rebound below 90 mg/dL in every patient: glucose output rises
        /// by this gain (per minute) times the distance below 90 (0 = none, as in the paper).
        /// A physiology outside the fitted model's family, for testing a ward's calibration.
        #[arg(long, default_value_t = 0.0)]
        counter_regulation: f64,
        #[command(flatten)]
        threads: ThreadsArgs,
        /// LQR weight on the glucose deviation, per (mg/dL)^2.
        #[arg(long, default_value_t = 1.0)]
        lqr_q: f64,
        /// LQR weight on the insulin deviation, per (U/h)^2.
        #[arg(long, default_value_t = 100.0)]
        lqr_r: f64,
        /// The LQG arms to run beside the chart, comma-separated.
        #[arg(long, value_enum, default_value = "paper,risk-bounded", value_delimiter = ',')]
        controller: Vec<ControllerArg>,
        #[command(flatten)]
        engine: EngineArgs,
        /// Also write every controller decision's window, as the service receives it, to
        /// windows.jsonl in the output folder (one course per patient, chart and arm): what
        /// `calibrate --input` reads.
        #[arg(long)]
        write_windows: bool,
        /// In the controller arms, decide at a nutrition change between the chart's checks from
        /// the forecast of the last BG instead of measuring one there (the paper measures: every
        /// intervention is followed by a BG). BG is then taken at the chart's times and at the
        /// checks the controller asks for.
        #[arg(long)]
        no_bg_at_feed_changes: bool,
        /// New admissions: the chart doses from admission, and the controller arms take over
        /// after this many hours of data (0 < K <= 24), each arm evaluated over the 24 h after
        /// K. Without it, the paper's trial (24 h of training data first).
        #[arg(long)]
        admission_hours: Option<f64>,
        #[command(flatten)]
        envelope: EnvelopeChoice,
    },
    /// Learn the drift of insulin sensitivity (omega) and the share of the fit's uncertainty
    /// about it that a forecast shows (kappa) from (window, next BG) pairs: a trial's
    /// windows (--input) or the audit log's recommendations (--database). Prints the PIT
    /// histogram and the reliability tables before and after, and writes a settings file for
    /// --risk-settings.
    Calibrate {
        /// JSON Lines file of windows (`simulate --write-windows` writes windows.jsonl); may be
        /// given more than once (each file's patients are its own).
        #[arg(long, conflicts_with = "database", required_unless_present = "database")]
        input: Vec<PathBuf>,
        /// Audit database URL: calibrate on the windows of its recommendations (read only).
        #[arg(long)]
        database: Option<String>,
        /// The settings file to write (refused when it exists, unless --force).
        #[arg(long = "output", visible_alias = "out", default_value = "risk-settings.json")]
        out: PathBuf,
        /// Overwrite --output (and --write-cases) when it exists.
        #[arg(long)]
        force: bool,
        /// The engine (its risk settings are the "before"; the others are kept).
        #[command(flatten)]
        engine: EngineArgs,
        #[command(flatten)]
        threads: ThreadsArgs,
        /// Also measure candidate corrections of the forecast's mean (a constant offset; a
        /// rebound below 130 or 150 mg/dL) for the at-check reliability; the file is unchanged.
        #[arg(long)]
        candidates: bool,
        /// Also write each (window, next BG) pair's model chances of a reading below 70 and
        /// 80 mg/dL, before and after the fitted spread and before any recalibration, with
        /// whether the reading fell below, as CSV (figures and outcomes only, sorted by the
        /// figures).
        #[arg(long, value_name = "FILE")]
        write_cases: Option<PathBuf>,
    },
    /// Learn the ward's prior for short windows: the population distribution of the MSG
    /// parameters (their logs' mean and covariance, each patient counted once) from the
    /// converged fits of windows with at least 20 h of data and no parameter at a bound, taken
    /// from the audit log's recommendations (--database, read only) or from a cohort file's
    /// windows (--cohort: the CSV or JSON Lines that `evaluate` reads, one window every 6 h).
    /// Writes a file for --prior.
    Prior {
        /// A cohort file (CSV, or JSON Lines for .jsonl), as `cohort` writes it.
        #[arg(long, conflicts_with = "database", required_unless_present = "database")]
        cohort: Option<PathBuf>,
        /// Audit database URL: learn from its recommendations (read only).
        #[arg(long)]
        database: Option<String>,
        /// The prior file to write (refused when it exists, unless --force).
        #[arg(long = "output", visible_alias = "out", default_value = "prior.json")]
        out: PathBuf,
        /// Overwrite --output when it exists.
        #[arg(long)]
        force: bool,
        /// The chart a cohort's windows are advised under (the fit does not depend on it).
        #[arg(long, default_value = "A")]
        protocol: String,
        /// Multiply the learned covariance by this factor (recorded in the file): a prior that
        /// holds 1/K of the information. The shipped population prior is widened by 4.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100))]
        widen: u32,
        #[command(flatten)]
        threads: ThreadsArgs,
    },
    /// Run the HTTP service (audit log in SQLite, created and migrated on first start, or in
    /// PostgreSQL, migrated with `migrate`).
    Serve(ServeConfig),
    /// Copy a live SQLite audit log to a new file (mode 0600) while the service runs, verify
    /// the copy and print its head: it holds every advice acknowledged before the backup began.
    /// Restore by stopping the service and putting the copy in the database's place.
    Backup {
        #[command(flatten)]
        database: DatabaseArgs,
        /// The new file to write (never overwritten).
        #[arg(long = "output", visible_alias = "out")]
        out: PathBuf,
    },
    /// Exit 0 when the service at --bind answers /healthz (for container health checks).
    Healthcheck {
        /// The service's address.
        #[arg(long, env = "GLYCEMIC_CDS_BIND", default_value = "127.0.0.1:8080")]
        bind: std::net::SocketAddr,
        /// Seconds to wait.
        #[arg(long, default_value_t = 3)]
        timeout_secs: u64,
    },
    /// Read windows (one JSON document, several one after another, or JSON Lines) and print one
    /// recommendation per window as JSON Lines. Exits 1 when any window was refused.
    Recommend {
        /// Input file; `-` or absent for standard input.
        #[arg(long, short, env = "GLYCEMIC_CDS_INPUT")]
        input: Option<PathBuf>,
        /// Output file; absent for standard output.
        #[arg(long, short, env = "GLYCEMIC_CDS_OUTPUT")]
        output: Option<PathBuf>,
        #[command(flatten)]
        engine: EngineArgs,
        #[command(flatten)]
        threads: ThreadsArgs,
        #[command(flatten)]
        controller: ControllerChoice,
        /// Read every input document as a FHIR R4 Bundle advised at this decision time (RFC 3339
        /// with an offset); needs --protocol.
        #[arg(long, requires = "protocol")]
        decision_time: Option<String>,
        /// The chart for FHIR Bundle input (A, B or a loaded chart's id); needs --decision-time.
        #[arg(long, requires = "decision_time")]
        protocol: Option<String>,
        #[command(flatten)]
        formulas: FormulasArgs,
        /// The ward's time zone (an IANA name): the clock the messages' times are on, as in
        /// `serve`. Default: the machine's.
        #[arg(long, env = "GLYCEMIC_CDS_TIME_ZONE")]
        time_zone: Option<String>,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("GLYCEMIC_CDS_LOG").unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .json()
        .init();
    use clap::{CommandFactory, FromArgMatches};
    let command = Cli::command();
    let help = environment_help(&command);
    let cli = match Cli::from_arg_matches(&command.after_help(help).get_matches()) {
        Ok(cli) => cli,
        Err(e) => e.exit(),
    };
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("glycemic-cds: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// The database URL with the password of `GLYCEMIC_CDS_DATABASE_PASSWORD_FILE` put in, when
/// that variable names a file (so that the password is never on a command line). The file
/// holds the password alone; surrounding whitespace is ignored.
fn with_password(url: &str) -> anyhow::Result<String> {
    let Some(path) = std::env::var_os("GLYCEMIC_CDS_DATABASE_PASSWORD_FILE") else { return Ok(url.to_string()) };
    let password = std::fs::read_to_string(&path)
        .with_context(|| format!("reading the database password file {}", std::path::Path::new(&path).display()))?;
    let password = password.trim();
    let (scheme, rest) = url.split_once("://").context("the database URL has no scheme://")?;
    anyhow::ensure!(
        matches!(scheme, "postgres" | "postgresql"),
        "GLYCEMIC_CDS_DATABASE_PASSWORD_FILE is for PostgreSQL URLs"
    );
    let (creds, host) = rest.split_once('@').context("a password needs a user: postgres://USER@HOST/DB")?;
    anyhow::ensure!(!creds.contains(':'), "the URL already holds a password; give it in the file only");
    Ok(format!("{scheme}://{creds}:{}@{host}", glycemic_cds::units::percent_encode(password)))
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.command {
        Command::Migrate { database } => {
            let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
            let applied = rt.block_on(glycemic_cds::service::Admin::migrate(&with_password(&database)?))?;
            if applied.is_empty() {
                println!("nothing to apply: the schema is up to date");
            } else {
                println!("applied {} migration(s): {}", applied.len(), applied.join(", "));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Audit { action } => {
            use glycemic_cds::commands::audit;
            let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
            match action {
                AuditAction::Export { out, force, database } => {
                    anyhow::ensure!(
                        force || !out.exists(),
                        "{} exists: give another --output, or --force to overwrite it",
                        out.display()
                    );
                    let n = rt.block_on(audit::export(&database.url()?, &out))?;
                    println!("{n} records written to {}", out.display());
                    Ok(ExitCode::SUCCESS)
                }
                AuditAction::Verify { file, expect_head, checkpoints, public_key, database } => {
                    let heads = audit::Heads::read(expect_head, checkpoints.as_deref(), public_key.as_deref())?;
                    let outcome = match file {
                        Some(f) => audit::verify_file(&f, &heads)?,
                        None => rt.block_on(audit::verify_database(&database.url()?, &heads))?,
                    };
                    println!("{}", outcome.text());
                    Ok(if outcome.broken.is_none() { ExitCode::SUCCESS } else { ExitCode::FAILURE })
                }
                AuditAction::Checkpoint { sign_key: None, database, .. } => {
                    println!("{}", rt.block_on(audit::checkpoint(&database.url()?))?);
                    Ok(ExitCode::SUCCESS)
                }
                AuditAction::Checkpoint { sign_key: Some(key), checkpoints, database } => {
                    let now = glycemic_cds::service::rfc3339(time::OffsetDateTime::now_utc());
                    let url = database.url()?;
                    println!("{}", rt.block_on(audit::signed_checkpoint(&url, &key, checkpoints.as_deref(), &now))?);
                    Ok(ExitCode::SUCCESS)
                }
            }
        }
        Command::Keys { action } => {
            let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
            match action {
                KeysAction::Create { role, user, expires_in, database } => {
                    let (id, key) =
                        rt.block_on(commands::keys::create(&database.url()?, role, user, expires_in.as_deref()))?;
                    println!("{} key {id} created. It is shown only now; store it safely.", role.as_str());
                    println!("{key}");
                }
                KeysAction::List { database } => {
                    print!("{}", commands::keys::listing(&rt.block_on(commands::keys::list(&database.url()?))?));
                }
                KeysAction::SigningKey { out } => {
                    anyhow::ensure!(!out.exists(), "{} exists: a signing key is never overwritten", out.display());
                    let signer = glycemic_cds::signing::HeadSigner::generate()?;
                    let public = signer.write(&out)?;
                    println!(
                        "signing key {} written to {} (mode 0600; readable by the service only) and its public key to {} (for the auditors)",
                        signer.key_id(),
                        out.display(),
                        public.display()
                    );
                }
                KeysAction::Revoke { id, database } => {
                    rt.block_on(commands::keys::revoke(&database.url()?, &id))?;
                    println!("key {id} revoked: refused from now on (within a second by a running service)");
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Cohort { patients, seed, out } => {
            anyhow::ensure!(patients > 0, "--patients must be positive");
            let n = commands::cohort::run(patients, seed, &out, &glycemic_cds::protocol::Charts::shipped())?;
            println!("{n} records of {patients} synthetic patients written to {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Evaluate { data, out, engine, threads, controller, envelope } => {
            threads.start()?;
            let charts = engine.charts()?;
            let (risk, _) = engine.risk()?;
            let (mut settings, _) = engine.with_prior(controller.controller.settings(risk))?;
            let e = envelope.envelope()?;
            settings.envelope = glycemic_cds::control::Envelope {
                rules: e.rules,
                without: e.without,
                fall_hold: e.fall_hold,
                ..settings.envelope
            };
            settings.fit.change.follow = envelope.follow_change.follow();
            let started = std::time::Instant::now();
            let (report, text) = commands::evaluate::run(&data, &out, &charts, &settings)?;
            println!("{text}");
            println!("\nresults in {} ({:.2} s)", out.display(), started.elapsed().as_secs_f64());
            // As `recommend`: 1 when some input was refused (the evaluation of the rest stands).
            if report.rejected_rows > 0 {
                eprintln!("{} row(s) refused: see {}", report.rejected_rows, out.join("rejected.csv").display());
                return Ok(ExitCode::FAILURE);
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Simulate {
            patients,
            groups,
            seed,
            out,
            charts: chosen,
            meter_cv,
            si_drift,
            counter_regulation,
            threads,
            lqr_q,
            lqr_r,
            controller,
            engine,
            write_windows,
            no_bg_at_feed_changes,
            admission_hours,
            envelope,
        } => {
            anyhow::ensure!(
                lqr_q > 0.0 && lqr_r > 0.0 && lqr_q.is_finite() && lqr_r.is_finite(),
                "--lqr-q and --lqr-r must be positive"
            );
            anyhow::ensure!(patients > 0 && groups > 0, "--patients and --groups must be positive");
            anyhow::ensure!((0.0..=0.5).contains(&meter_cv), "--meter-cv must be in [0, 0.5]");
            anyhow::ensure!((0.0..=0.9).contains(&si_drift), "--si-drift must be in [0, 0.9]");
            anyhow::ensure!(
                (0.0..=0.2).contains(&counter_regulation),
                "--counter-regulation must be in [0, 0.2] per minute"
            );
            anyhow::ensure!(
                admission_hours.is_none_or(|k| k > 0.0 && k <= 24.0),
                "--admission-hours must be in (0, 24]"
            );
            threads.start()?;
            let charts = engine.charts()?;
            let (risk, _) = engine.risk()?;
            let cohort = glycemic_cds::sim::cohort::CohortSettings {
                patients,
                groups,
                seed,
                meter_cv,
                si_drift,
                counter_regulation_per_min: counter_regulation,
            };
            let opts = commands::simulate::SimulateOptions {
                cohort,
                protocols: chosen,
                out: out.clone(),
                weights: glycemic_cds::control::LqrWeights { q: lqr_q, r: lqr_r },
                controllers: {
                    let weights = glycemic_cds::control::LqrWeights { q: lqr_q, r: lqr_r };
                    let mut chosen: Vec<_> = controller.iter().map(|c| c.controller(weights, risk)).collect();
                    chosen.dedup();
                    chosen
                },
                write_windows,
                bg_at_feed_changes: !no_bg_at_feed_changes,
                prior: engine.prior()?,
                admission_h: admission_hours,
                envelope: envelope.envelope()?,
                follow_change: envelope.follow_change.follow(),
            };
            let started = std::time::Instant::now();
            let summaries = commands::simulate::run(&opts, &charts)?;
            println!("{}", commands::simulate::report(&summaries));
            println!("results in {} ({:.2} s)", out.display(), started.elapsed().as_secs_f64());
            Ok(ExitCode::SUCCESS)
        }
        Command::Serve(config) => {
            let opts = config.options()?;
            tokio::runtime::Runtime::new().context("starting the runtime")?.block_on(commands::serve::run(opts))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Calibrate { input, database, out, force, engine, threads, candidates, write_cases } => {
            for (flag, path) in [("--output", Some(&out)), ("--write-cases", write_cases.as_ref())] {
                if let Some(path) = path {
                    anyhow::ensure!(
                        force || !path.exists(),
                        "{} exists: give another {flag}, or --force to overwrite it",
                        path.display()
                    );
                }
            }
            threads.start()?;
            let charts = engine.charts()?;
            let (risk, _) = engine.risk()?;
            // With --prior the decisions are re-made with it, so that the spread is learned for
            // the fits the service will make.
            let (settings, _) = engine.with_prior(ControllerArg::RiskBounded.settings(risk))?;
            let (windows, source) = match (input.is_empty(), database) {
                (false, _) => {
                    let mut windows = Vec::new();
                    let mut names = Vec::new();
                    for (k, path) in input.iter().enumerate() {
                        let mut w = commands::calibrate::read_windows(path, &charts)?;
                        if input.len() > 1 {
                            // Each file's patients are its own.
                            w.iter_mut().for_each(|w| w.patient_id = format!("{k}:{}", w.patient_id));
                        }
                        windows.extend(w);
                        names.push(path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default());
                    }
                    let files = if names.len() > 1 { "windows files" } else { "windows file" };
                    (windows, format!("{files} {}", names.join(", ")))
                }
                (true, Some(database)) => {
                    let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
                    let (w, skipped) = rt.block_on(commands::calibrate::audit_windows(&with_password(&database)?))?;
                    if skipped > 0 {
                        eprintln!("{skipped} recommendation record(s) skipped: their window could not be read back");
                    }
                    (w, "audit log".to_string())
                }
                (true, None) => anyhow::bail!("give --input FILE or --database URL"),
            };
            let created = glycemic_cds::units::rfc3339(time::OffsetDateTime::now_utc());
            let (file, text) = commands::calibrate::run(
                &windows,
                &source,
                &charts,
                &settings,
                &created,
                candidates,
                write_cases.as_deref(),
            )?;
            println!("{text}");
            let mut json = serde_json::to_string_pretty(&file)?;
            json.push('\n');
            std::fs::write(&out, json).with_context(|| format!("writing {}", out.display()))?;
            let kappa = if risk.spread == glycemic_cds::control::SpreadMethod::BetaOnly {
                format!("kappa {:.4} (was {:.4})", file.risk.se_scale, risk.se_scale)
            } else {
                format!(
                    "share of the whole fit's covariance {} (was {})",
                    file.risk.covariance_scale, risk.covariance_scale
                )
            };
            println!(
                "omega {:.4} per sqrt(h) (was {:.4}), {kappa} from {} pairs: written to {}",
                file.risk.omega_per_sqrt_h,
                risk.omega_per_sqrt_h,
                file.provenance.pairs,
                out.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Prior { cohort, database, out, force, protocol, widen, threads } => {
            anyhow::ensure!(
                force || !out.exists(),
                "{} exists: give another --output, or --force to overwrite it",
                out.display()
            );
            threads.start()?;
            // The fits that teach a prior are made without one (the paper's MLE).
            let mle =
                Engine::new(glycemic_cds::protocol::Charts::shipped(), glycemic_cds::advice::AdviceSettings::default());
            let (samples, source) = match (cohort, database) {
                (Some(path), _) => {
                    anyhow::ensure!(mle.charts.get(&protocol).is_some(), "unknown --protocol {protocol:?}");
                    let engine = &mle;
                    let (samples, rejected) = commands::prior::cohort_samples(&path, engine, &protocol)?;
                    if rejected > 0 {
                        eprintln!("{rejected} row(s) of {} refused by the loader", path.display());
                    }
                    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                    (samples, format!("cohort file {name}"))
                }
                (None, Some(database)) => {
                    let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
                    let samples = rt.block_on(commands::prior::audit_samples(&with_password(&database)?, &mle))?;
                    if samples.refitted > 0 {
                        eprintln!("{} stored fit(s) made under a prior were made again without it", samples.refitted);
                    }
                    (samples, "audit log".to_string())
                }
                (None, None) => anyhow::bail!("give --cohort FILE or --database URL"),
            };
            let (file, text) = commands::prior::learn(&samples, &source, time::OffsetDateTime::now_utc(), widen)?;
            print!("{text}");
            let mut json = serde_json::to_string_pretty(&file)?;
            json.push('\n');
            std::fs::write(&out, json).with_context(|| format!("writing {}", out.display()))?;
            println!("written to {}", out.display());
            Ok(ExitCode::SUCCESS)
        }
        Command::Backup { database, out } => {
            let rt = tokio::runtime::Runtime::new().context("starting the runtime")?;
            let outcome = rt.block_on(commands::backup::run(&database.url()?, &out))?;
            match outcome.broken {
                None => {
                    println!(
                        "backup {}: {} records, head {}:{}, verified",
                        out.display(),
                        outcome.records,
                        outcome.records,
                        outcome.head
                    );
                    Ok(ExitCode::SUCCESS)
                }
                Some(_) => {
                    println!("backup {} does not verify: {}", out.display(), outcome.text());
                    Ok(ExitCode::FAILURE)
                }
            }
        }
        Command::Healthcheck { bind, timeout_secs } => {
            commands::healthcheck::run(bind, std::time::Duration::from_secs(timeout_secs))?;
            Ok(ExitCode::SUCCESS)
        }
        Command::Recommend {
            input,
            output,
            engine,
            threads,
            controller,
            decision_time,
            protocol,
            formulas,
            time_zone,
        } => {
            threads.start()?;
            let charts = engine.charts()?;
            let (risk, risk_provenance) = engine.risk()?;
            let (settings, prior_provenance) = engine.with_prior(controller.controller.settings(risk))?;
            let engine = Engine {
                formulas: formulas.load()?,
                risk_provenance,
                prior_provenance,
                zone: match time_zone {
                    Some(name) => glycemic_cds::local_time::WardZone::named(&name)?,
                    None => glycemic_cds::local_time::WardZone::system(),
                },
                ..Engine::new(charts, settings)
            };
            let bundle = decision_time.zip(protocol).map(|(decision_time, protocol)| {
                glycemic_cds::fhir::BundleContext { decision_time, protocol, patient_id: None, fhir_server: None }
            });
            let reader: Box<dyn std::io::BufRead> = match input.as_deref() {
                None => Box::new(std::io::stdin().lock()),
                Some(p) if p.as_os_str() == "-" => Box::new(std::io::stdin().lock()),
                Some(p) => Box::new(BufReader::new(
                    std::fs::File::open(p).with_context(|| format!("opening {}", p.display()))?,
                )),
            };
            let writer: Box<dyn std::io::Write> = match output.as_deref() {
                None => Box::new(BufWriter::new(std::io::stdout().lock())),
                Some(p) => Box::new(BufWriter::new(
                    std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
                )),
            };
            // Advice is for now: decision times are checked against this clock.
            let now = time::OffsetDateTime::now_utc();
            let summary = commands::recommend::run(reader, writer, &engine, Some(now), bundle.as_ref())?;
            tracing::info!(ok = summary.ok, failed = summary.failed, "recommend finished");
            Ok(if summary.failed == 0 { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
    }
}
