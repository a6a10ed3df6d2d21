//! The ward's prior: a population distribution of the MSG parameters, learned from the fits of
//! the ward's own patients, for maximum-a-posteriori fits of short windows.
//!
//! The prior is a multivariate normal over the logs of the four parameters, in the order of
//! [`PRIOR_PARAMETERS`]: `(ln G_b, ln gamma, ln beta, ln sigma)`. Logs, because each parameter
//! is positive and spreads over a factor rather than a margin between patients.
//!
//! # Learning it
//!
//! [`Prior::learn`] takes one log-parameter vector per fit, labelled by patient. A patient's
//! fits are averaged first, so that each patient counts once (a long stay, refitted every few
//! hours, would otherwise stand for the ward). The prior is then the mean and the sample
//! covariance (denominator `n - 1`) of the patients' averages. The spread therefore holds both
//! the differences between patients and what is left of each patient's estimation noise: a
//! little wider than the population's true spread, which errs towards the data.
//!
//! Which fits qualify (converged, at least 20 h of data, no parameter at a bound, made without a
//! prior) is the caller's choice: `service::prior` applies it to stored and recomputed
//! recommendations alike.

use serde::{Deserialize, Serialize};

/// The prior's coordinates, in order.
pub const PRIOR_PARAMETERS: [&str; 4] =
    ["ln_basal_glucose_mg_dl", "ln_gamma_per_h", "ln_beta_mg_dl_per_u", "ln_sigma_mg_dl"];

/// Index of `ln beta` in [`PRIOR_PARAMETERS`].
pub const LN_BETA: usize = 2;

/// The fewest patients a prior is learned from: a 4 x 4 covariance from fewer is mostly noise.
pub const MIN_PRIOR_PATIENTS: usize = 10;

/// A multivariate normal prior over `(ln G_b, ln gamma, ln beta, ln sigma)`, built only valid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Prior {
    /// The mean of each log parameter.
    mean: [f64; 4],
    /// Their covariance (symmetric, positive definite).
    covariance: [[f64; 4]; 4],
    /// The inverse of the covariance.
    #[serde(skip)]
    precision: [[f64; 4]; 4],
}

/// Why a prior cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PriorError {
    /// A value that is not a finite number.
    #[error("{0} is not a finite number")]
    NotFinite(&'static str),
    /// The covariance is not symmetric.
    #[error("the covariance is not symmetric (entry {0},{1} differs from {1},{0})")]
    NotSymmetric(usize, usize),
    /// The covariance is not positive definite: some combination of parameters has no spread.
    #[error("the covariance is not positive definite: some combination of the parameters does not vary")]
    NotPositiveDefinite,
    /// Too few patients to learn from.
    #[error("{0} patients qualify; a prior needs at least {MIN_PRIOR_PATIENTS}")]
    TooFewPatients(usize),
}

impl Prior {
    /// A prior with this mean and covariance, in the order of [`PRIOR_PARAMETERS`].
    pub fn new(mean: [f64; 4], covariance: [[f64; 4]; 4]) -> Result<Prior, PriorError> {
        if mean.iter().any(|m| !m.is_finite()) {
            return Err(PriorError::NotFinite("a mean"));
        }
        if covariance.iter().flatten().any(|c| !c.is_finite()) {
            return Err(PriorError::NotFinite("a covariance entry"));
        }
        for (i, row) in covariance.iter().enumerate() {
            for (j, column) in covariance.iter().enumerate().take(i) {
                let (a, b) = (row[j], column[i]);
                if (a - b).abs() > 1e-12 * (a.abs() + b.abs()).max(1e-300) {
                    return Err(PriorError::NotSymmetric(i, j));
                }
            }
        }
        let m = nalgebra::Matrix4::from_fn(|i, j| covariance[i][j]);
        let cholesky = m.cholesky().ok_or(PriorError::NotPositiveDefinite)?;
        let inverse = cholesky.inverse();
        let precision: [[f64; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| inverse[(i, j)]));
        if precision.iter().flatten().any(|p| !p.is_finite()) {
            return Err(PriorError::NotPositiveDefinite);
        }
        Ok(Prior { mean, covariance, precision })
    }

    /// Learns a prior from `(patient, log parameters)` samples: each patient's samples averaged,
    /// then the mean and sample covariance of the patients. Returns the prior, the number of
    /// patients and the number of samples. Patients are taken in the order of their labels, so
    /// that the result does not depend on the order of the samples beyond rounding.
    pub fn learn<'a>(samples: impl IntoIterator<Item = (&'a str, [f64; 4])>) -> Result<Learned, PriorError> {
        let mut by_patient: std::collections::BTreeMap<&str, ([f64; 4], usize)> = Default::default();
        let mut fits = 0;
        for (patient, x) in samples {
            let (sum, n) = by_patient.entry(patient).or_insert(([0.0; 4], 0));
            for (s, v) in sum.iter_mut().zip(x) {
                *s += v;
            }
            *n += 1;
            fits += 1;
        }
        let patients = by_patient.len();
        if patients < MIN_PRIOR_PATIENTS {
            return Err(PriorError::TooFewPatients(patients));
        }
        let averages: Vec<[f64; 4]> = by_patient.values().map(|(sum, n)| sum.map(|s| s / *n as f64)).collect();
        let n = patients as f64;
        let mean: [f64; 4] = std::array::from_fn(|i| averages.iter().map(|a| a[i]).sum::<f64>() / n);
        let covariance: [[f64; 4]; 4] = std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                averages.iter().map(|a| (a[i] - mean[i]) * (a[j] - mean[j])).sum::<f64>() / (n - 1.0)
            })
        });
        Ok(Learned { prior: Prior::new(mean, covariance)?, patients, fits })
    }

    /// The mean, in the order of [`PRIOR_PARAMETERS`].
    pub fn mean(&self) -> [f64; 4] {
        self.mean
    }

    /// The covariance.
    pub fn covariance(&self) -> [[f64; 4]; 4] {
        self.covariance
    }

    /// The inverse of the covariance: the information the prior holds.
    pub fn precision(&self) -> [[f64; 4]; 4] {
        self.precision
    }

    /// This prior with its covariance multiplied by `factor` (the same mean): a prior that
    /// holds `1 / factor` of the information. `None` when the factor is not positive.
    pub fn widened(&self, factor: f64) -> Option<Prior> {
        (factor.is_finite() && factor > 0.0)
            .then(|| Prior::new(self.mean, self.covariance.map(|row| row.map(|c| c * factor))).ok())
            .flatten()
    }

    /// The prior's negative log density at `x`, up to a constant: `0.5 (x - m)' P (x - m)`.
    pub fn neg_log_density(&self, x: &[f64; 4]) -> f64 {
        let d: [f64; 4] = std::array::from_fn(|i| x[i] - self.mean[i]);
        let mut q = 0.0;
        for i in 0..4 {
            for j in 0..4 {
                q += d[i] * self.precision[i][j] * d[j];
            }
        }
        0.5 * q
    }
}

/// A prior learned from fits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Learned {
    /// The prior.
    pub prior: Prior,
    /// Patients it was learned from.
    pub patients: usize,
    /// Fits among them.
    pub fits: usize,
}

/// The format tag of a prior file.
pub const PRIOR_FORMAT: &str = "glycemic-cds prior 1";

/// Where a prior came from: recorded with every audit record made under it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorProvenance {
    /// What it was learned from: an audit database (without its password) or a cohort file.
    pub source: String,
    /// Patients, each counted once.
    pub patients: usize,
    /// The fits averaged into them.
    pub fits: usize,
    /// When the file was written (RFC 3339).
    pub created: String,
    /// The engine that wrote the file.
    pub engine_version: String,
    /// The factor its learned covariance was multiplied by (`prior --widen`), when not 1: the
    /// shipped population prior's is widened so that a ward's own data dominate its fits.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub covariance_widened_by: Option<u32>,
}

/// The shipped population prior's file (`priors/population.json`, how it was made is in
/// `priors/README.md`).
const POPULATION_PRIOR_JSON: &str = include_str!("../../priors/population.json");

/// The shipped population prior and its provenance: the fit's prior when no `--prior` is given
/// (spec R9). Parsed from the file built into the program; a unit test reads it.
pub fn population_prior() -> (Prior, PriorProvenance) {
    static PARSED: std::sync::OnceLock<(Prior, PriorProvenance)> = std::sync::OnceLock::new();
    PARSED
        .get_or_init(|| match PriorFile::parse(POPULATION_PRIOR_JSON.as_bytes()) {
            Ok((file, prior)) => (prior, file.provenance),
            // The file is part of the program, read by a unit test below: this cannot happen in
            // a build whose tests pass.
            Err(e) => unreachable!("priors/population.json: {e}"),
        })
        .clone()
}

/// A prior file, as `prior` writes it and `--prior` reads it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PriorFile {
    /// [`PRIOR_FORMAT`].
    pub format: String,
    /// The coordinates, [`PRIOR_PARAMETERS`].
    pub parameters: Vec<String>,
    /// The mean of each coordinate.
    pub mean: [f64; 4],
    /// The covariance, row by row.
    pub covariance: [[f64; 4]; 4],
    /// Where it came from.
    pub provenance: PriorProvenance,
}

impl PriorFile {
    /// The file of a learned prior.
    pub fn new(prior: &Prior, provenance: PriorProvenance) -> PriorFile {
        PriorFile {
            format: PRIOR_FORMAT.into(),
            parameters: PRIOR_PARAMETERS.iter().map(|p| p.to_string()).collect(),
            mean: prior.mean,
            covariance: prior.covariance,
            provenance,
        }
    }

    /// Reads and checks a prior file's bytes; the error names the field.
    pub fn parse(bytes: &[u8]) -> Result<(PriorFile, Prior), String> {
        let mut de = serde_json::Deserializer::from_slice(bytes);
        let file: PriorFile = serde_path_to_error::deserialize(&mut de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            if path == "." || path.is_empty() { inner.to_string() } else { format!("{path}: {inner}") }
        })?;
        if file.format != PRIOR_FORMAT {
            return Err(format!("format: {:?} is not {PRIOR_FORMAT:?}", file.format));
        }
        if file.parameters.iter().map(String::as_str).ne(PRIOR_PARAMETERS) {
            return Err(format!("parameters: must be {PRIOR_PARAMETERS:?}, in that order"));
        }
        let prior = Prior::new(file.mean, file.covariance).map_err(|e| format!("covariance: {e}"))?;
        Ok((file, prior))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn diagonal(v: [f64; 4]) -> [[f64; 4]; 4] {
        std::array::from_fn(|i| std::array::from_fn(|j| if i == j { v[i] } else { 0.0 }))
    }

    #[test]
    fn a_prior_refuses_a_covariance_it_cannot_invert() {
        let m = [5.0, -1.0, 2.0, 3.0];
        assert!(Prior::new(m, diagonal([0.1, 0.2, 0.3, 0.4])).is_ok());
        assert_eq!(Prior::new(m, diagonal([0.1, 0.0, 0.3, 0.4])), Err(PriorError::NotPositiveDefinite));
        let mut c = diagonal([0.1, 0.2, 0.3, 0.4]);
        c[0][1] = 0.05;
        assert_eq!(Prior::new(m, c), Err(PriorError::NotSymmetric(1, 0)));
        assert_eq!(Prior::new([f64::NAN, 0.0, 0.0, 0.0], diagonal([1.0; 4])), Err(PriorError::NotFinite("a mean")));
    }

    #[test]
    fn each_patient_counts_once_whatever_its_number_of_fits() {
        // Ten patients at distinct points; patient "p0" has its point nine more times.
        let point = |k: usize| [k as f64, (k * k) as f64 / 10.0, (k as f64).sin(), (k % 3) as f64];
        let names: Vec<String> = (0..10).map(|k| format!("p{k}")).collect();
        let once: Vec<(&str, [f64; 4])> = (0..10).map(|k| (names[k].as_str(), point(k))).collect();
        let mut repeated = once.clone();
        repeated.extend((0..9).map(|_| ("p0", point(0))));
        let a = Prior::learn(once.iter().copied()).unwrap();
        let b = Prior::learn(repeated.iter().copied()).unwrap();
        assert_eq!((a.patients, a.fits, b.patients, b.fits), (10, 10, 10, 19));
        for i in 0..4 {
            assert_relative_eq!(a.prior.mean()[i], b.prior.mean()[i], epsilon = 1e-12);
            for j in 0..4 {
                assert_relative_eq!(a.prior.covariance()[i][j], b.prior.covariance()[i][j], epsilon = 1e-12);
            }
        }
        // The mean and the covariance by hand, for one pair of coordinates.
        let xs: Vec<f64> = (0..10).map(|k| point(k)[0]).collect();
        let ys: Vec<f64> = (0..10).map(|k| point(k)[1]).collect();
        let (mx, my) = (xs.iter().sum::<f64>() / 10.0, ys.iter().sum::<f64>() / 10.0);
        let cxy = xs.iter().zip(&ys).map(|(x, y)| (x - mx) * (y - my)).sum::<f64>() / 9.0;
        assert_relative_eq!(a.prior.mean()[0], 4.5, epsilon = 1e-12);
        assert_relative_eq!(a.prior.covariance()[0][1], cxy, epsilon = 1e-12);
        // A patient's fits are averaged: two fits at 0 and 2 stand for one patient at 1.
        let mut split = once.clone();
        split[1] = ("p1", [0.0, 0.0, 0.0, 0.0]);
        split.push(("p1", [2.0, 0.2, 2.0 * (1.0f64).sin(), 2.0]));
        let c = Prior::learn(split.iter().copied()).unwrap();
        assert_relative_eq!(c.prior.mean()[0], a.prior.mean()[0], epsilon = 1e-12);
        assert_eq!(Prior::learn(once[..9].iter().copied()), Err(PriorError::TooFewPatients(9)));
    }

    #[test]
    fn the_precision_is_the_inverse_of_the_covariance() {
        let c = [[0.04, 0.01, -0.02, 0.0], [0.01, 0.5, 0.1, 0.02], [-0.02, 0.1, 0.6, 0.05], [0.0, 0.02, 0.05, 0.1]];
        let p = Prior::new([5.0, -1.0, 2.0, 3.0], c).unwrap();
        let (a, b) =
            (nalgebra::Matrix4::from_fn(|i, j| c[i][j]), nalgebra::Matrix4::from_fn(|i, j| p.precision()[i][j]));
        let id = a * b;
        for i in 0..4 {
            for j in 0..4 {
                assert_relative_eq!(id[(i, j)], if i == j { 1.0 } else { 0.0 }, epsilon = 1e-10);
            }
        }
        assert_relative_eq!(p.neg_log_density(&p.mean()), 0.0, epsilon = 1e-15);
    }

    #[test]
    fn a_prior_file_round_trips_and_names_what_is_wrong() {
        let prior = Prior::new([5.0, -1.0, 2.0, 3.0], diagonal([0.1, 0.2, 0.3, 0.4])).unwrap();
        let provenance = PriorProvenance {
            source: "cohort file ward.csv".into(),
            patients: 10,
            fits: 40,
            created: "2026-12-21T00:00:00Z".into(),
            engine_version: "x".into(),
            covariance_widened_by: None,
        };
        let text = serde_json::to_string(&PriorFile::new(&prior, provenance)).unwrap();
        assert!(!text.contains("widened"), "an unwidened prior's file does not name a factor: {text}");
        let (file, back) = PriorFile::parse(text.as_bytes()).unwrap();
        assert_eq!(back, prior);
        assert_eq!(file.provenance.fits, 40);
        let e = PriorFile::parse(text.replace("ln_gamma_per_h", "ln_gamma").as_bytes()).unwrap_err();
        assert!(e.starts_with("parameters"), "{e}");
        let e = PriorFile::parse(text.replace("0.2,", "-0.2,").as_bytes()).unwrap_err();
        assert!(e.contains("positive definite"), "{e}");
        let e = PriorFile::parse(text.replace("\"fits\":40", "\"fits\":\"many\"").as_bytes()).unwrap_err();
        assert!(e.contains("provenance.fits"), "{e}");
    }

    #[test]
    fn the_shipped_population_prior_reads_and_is_the_learned_one_widened() {
        let (prior, provenance) = population_prior();
        let widened = provenance.covariance_widened_by.expect("the shipped prior is widened");
        assert!(widened > 1, "{widened}");
        assert!(provenance.patients >= 100 && provenance.source.contains("cohort"), "{provenance:?}");
        // Its median patient is a plausible ICU patient: basal glucose 100-200 mg/dL, insulin
        // effect 5-60 mg/dL per U/h of steady state, noise 3-30 mg/dL.
        let m = prior.mean().map(f64::exp);
        assert!((100.0..200.0).contains(&m[0]) && (5.0..60.0).contains(&m[2]) && (3.0..30.0).contains(&m[3]), "{m:?}");
        let narrow = prior.widened(1.0 / widened as f64).unwrap();
        assert_relative_eq!(
            narrow.widened(widened as f64).unwrap().covariance()[2][2],
            prior.covariance()[2][2],
            max_relative = 1e-12
        );
        assert!(prior.widened(0.0).is_none() && prior.widened(f64::NAN).is_none());
    }
}
