//! The command-line jobs. `main` parses the arguments and calls one of these.

pub mod cohort;
pub mod evaluate;
pub mod keys;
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
