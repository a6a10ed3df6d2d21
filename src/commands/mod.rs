//! The command-line jobs. `main` parses the arguments and calls one of these.

pub mod audit;
pub mod backup;
pub mod calibrate;
pub mod cohort;
pub mod evaluate;
pub mod healthcheck;
pub mod keys;
pub mod prior;
pub mod recommend;
pub mod serve;
pub mod simulate;

use std::path::Path;

use anyhow::Context;

use crate::protocol::Charts;

/// The shipped charts plus every `*.toml` chart file in `dir` (a chart with the id of a shipped
/// one replaces it). A broken chart file stops the command with its name and the reason.
pub fn load_charts(dir: Option<&Path>) -> anyhow::Result<Charts> {
    let mut charts = Charts::shipped();
    if let Some(dir) = dir {
        let mut paths: Vec<_> = std::fs::read_dir(dir)
            .with_context(|| format!("reading protocol directory {}", dir.display()))?
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "toml"))
            .collect();
        paths.sort();
        for path in paths {
            let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
            charts.add_toml(&text).with_context(|| format!("loading chart {}", path.display()))?;
        }
    }
    Ok(charts)
}

/// Progress of a long job: a bar on a terminal, otherwise a plain log line at every tenth of the
/// way (so a job run from a script or CI still says how far it is).
pub struct Progress {
    bar: indicatif::ProgressBar,
    total: u64,
    what: &'static str,
    logged_tenths: std::sync::atomic::AtomicU64,
    terminal: bool,
}

impl Progress {
    /// Progress over `total` items called `what`; a bar when standard error is a terminal.
    pub fn new(total: u64, what: &'static str) -> Self {
        let terminal = std::io::IsTerminal::is_terminal(&std::io::stderr());
        let bar = indicatif::ProgressBar::new(total);
        if terminal {
            bar.set_style(
                indicatif::ProgressStyle::with_template(&format!(
                    "{{bar:40}} {{pos}}/{{len}} {what}, {{elapsed}} elapsed, {{eta}} left"
                ))
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
            );
        } else {
            bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        Progress { bar, total, what, logged_tenths: std::sync::atomic::AtomicU64::new(0), terminal }
    }

    /// `done` items are done.
    pub fn set(&self, done: u64) {
        self.bar.set_position(done);
        if !self.terminal && self.total > 0 {
            let tenths = done * 10 / self.total;
            let before = self.logged_tenths.fetch_max(tenths, std::sync::atomic::Ordering::Relaxed);
            if tenths > before {
                tracing::info!(done, total = self.total, "{} {done}/{} done", self.what, self.total);
            }
        }
    }

    /// The job is over.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}

/// The risk settings of a `--risk-settings` file, or the shipped defaults, with where they came
/// from. A file that does not parse or holds an unusable value stops the command, naming the
/// field.
pub fn load_risk_settings(
    path: Option<&Path>,
) -> anyhow::Result<(crate::control::RiskSettings, crate::control::Provenance)> {
    let Some(path) = path else {
        return Ok((crate::control::RiskSettings::default(), crate::control::shipped_provenance()));
    };
    let bytes = std::fs::read(path).with_context(|| format!("reading the risk settings file {}", path.display()))?;
    let file = crate::control::RiskSettingsFile::parse(&bytes)
        .map_err(|e| anyhow::anyhow!("the risk settings file {}: {e}", path.display()))?;
    Ok((file.risk, file.provenance))
}

/// The ward's prior of a `--prior` file (written by `prior`), with its provenance; `None`
/// without the option. A file that does not parse or holds an unusable covariance stops the
/// command, naming the field.
/// `--prior`: a ward's prior file, or `none` for the paper's MLE; absent, the shipped
/// population prior.
#[derive(Debug, Clone, PartialEq)]
pub enum PriorArg {
    /// `--prior none`: no prior, the paper's maximum-likelihood fit.
    None,
    /// `--prior FILE`: a ward's prior written by `prior`.
    File(std::path::PathBuf),
}

impl std::str::FromStr for PriorArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "" => Err("give a prior file, or none".into()),
            "none" => Ok(PriorArg::None),
            path => Ok(PriorArg::File(path.into())),
        }
    }
}

/// The prior `--prior` asks for: the file's (a ward's), none, or when absent the shipped
/// population prior.
pub fn load_prior(arg: Option<&PriorArg>) -> anyhow::Result<Option<crate::advice::PriorInUse>> {
    let path = match arg {
        None => return Ok(Some(crate::advice::PriorInUse::population())),
        Some(PriorArg::None) => return Ok(None),
        Some(PriorArg::File(path)) => path,
    };
    let bytes = std::fs::read(path).with_context(|| format!("reading the prior file {}", path.display()))?;
    let (file, prior) = crate::model::PriorFile::parse(&bytes)
        .map_err(|e| anyhow::anyhow!("the prior file {}: {e}", path.display()))?;
    Ok(Some(crate::advice::PriorInUse { prior, provenance: file.provenance, ward: true }))
}
