//! `glycemic-cds cohort`: a synthetic ward in the retrospective loader's CSV form.

use std::path::Path;

use anyhow::Context;

use crate::protocol::Charts;
use crate::sim::ward;

/// Writes `patients` synthetic ward patients from `seed` to `out`; returns the record count.
pub fn run(patients: usize, seed: u64, out: &Path, charts: &Charts) -> anyhow::Result<usize> {
    let records = ward::ward(patients, seed, charts);
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = std::fs::File::create(out).with_context(|| format!("creating {}", out.display()))?;
    ward::write_csv(&records, std::io::BufWriter::new(file))?;
    Ok(records.len())
}
