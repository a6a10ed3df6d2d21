//! `glycemic-cds prior`: the ward's prior, learned from the audit log's recommendations or from
//! a cohort file's windows, written as a file for `--prior` (`service::prior` has the rule).

use std::path::Path;

use anyhow::Context;
use rayon::prelude::*;

use crate::model::PriorFile;
use crate::service::Engine;
use crate::service::prior::{Samples, advise_request, cohort_windows};
use crate::wire::RecommendationRecord;

/// The samples of every recommendation in the audit log at `database` (read only: a SQLite
/// file that does not exist is refused, not created); fits made under a prior are made again
/// by `mle`, an engine without one.
pub async fn audit_samples(database: &str, mle: &Engine) -> anyhow::Result<Samples> {
    let admin = super::audit::open(database).await?;
    let mut samples = Samples::default();
    // The chain's content is `{"sequence": n, "record": ...}`.
    #[derive(serde::Deserialize)]
    struct Content {
        record: serde_json::Value,
    }
    let read = admin.each_row(|r| -> anyhow::Result<()> {
        let record = serde_json::from_str::<Content>(&r.content).ok().map(|c| c.record);
        if let Some(rec) = record
            .filter(|c| c["kind"] == crate::service::Kind::Recommendation.as_str())
            .and_then(|c| serde_json::from_value::<RecommendationRecord>(c).ok())
        {
            samples.add_record(mle, &rec);
        }
        Ok(())
    });
    let read = read.await;
    admin.close().await;
    read?;
    Ok(samples)
}

/// The samples of a cohort file's windows (the retrospective formats: CSV, or JSON Lines for
/// `.jsonl`), each advised by `engine` as the service would; returns them and the rows refused
/// by the loader.
pub fn cohort_samples(path: &Path, engine: &Engine, protocol: &str) -> anyhow::Result<(Samples, usize)> {
    let loaded = super::evaluate::load(path)?;
    let requests: Vec<_> = loaded.patients.iter().flat_map(|p| cohort_windows(p, protocol)).collect();
    let bar = super::Progress::new(requests.len() as u64, "windows");
    let done = std::sync::atomic::AtomicU64::new(0);
    let answers: Vec<_> = requests
        .par_iter()
        .map(|r| {
            let a = advise_request(engine, r);
            bar.set(done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1);
            a
        })
        .collect();
    bar.finish();
    let mut samples = Samples::default();
    for (request, answer) in requests.iter().zip(answers) {
        let rec = answer.with_context(|| format!("advising a window of patient {:?}", request.patient_id))?;
        samples.add(&rec);
    }
    Ok((samples, loaded.rejected.len()))
}

/// The prior file of `samples`, and a summary for the operator.
pub fn learn(
    samples: &Samples,
    source: &str,
    created: time::OffsetDateTime,
    widen: u32,
) -> anyhow::Result<(PriorFile, String)> {
    let file = samples.learn(source, created, widen).map_err(|e| {
        anyhow::anyhow!(
            "{e} ({} of {} recommendations qualify: converged, at least {} h of glucose data, no parameter at a bound, no prior)",
            samples.samples.len(),
            samples.recommendations,
            crate::service::prior::MIN_SPAN_H
        )
    })?;
    let sd = |i: usize| file.covariance[i][i].sqrt();
    let mut text = format!(
        "prior from {} fits of {} patients ({} recommendations read)\n",
        file.provenance.fits, file.provenance.patients, samples.recommendations
    );
    text += &format!("{:<26} {:>10} {:>8} {:>22}\n", "parameter", "mean", "sd", "median (x/÷ 1 sd)");
    for (i, name) in crate::model::PRIOR_PARAMETERS.iter().enumerate() {
        let (m, s) = (file.mean[i], sd(i));
        text +=
            &format!("{name:<26} {m:>10.4} {s:>8.4} {:>10.3} ({:.3}-{:.3})\n", m.exp(), (m - s).exp(), (m + s).exp());
    }
    Ok((file, text))
}
