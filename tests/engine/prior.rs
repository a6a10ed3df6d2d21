//! The ward's prior on short windows: how well `ln beta` is recovered by the maximum-a-posteriori
//! fit against the maximum-likelihood fit, on simulated patients whose parameters are known.
//!
//! Patients are simulated exactly from the MSG model (`msg_sim`), so the truth is the parameter
//! the data came from. Their parameters are drawn from a population whose spread is that of the
//! synthetic ward's fits (`glycemic-cds prior --cohort` on `cohort --seed 501`): the logs of
//! `G_b`, `gamma`, `beta` and `sigma` normal around 140 mg/dL, 1 /h, 15 mg/dL per U and
//! 10 mg/dL, with standard deviations 0.15, 0.4, 0.6 and 0.27. BG is measured hourly over a day
//! under insulin and feed schedules that change every few hours.
//!
//! A second table does the same on ICUMM patients (the trial's nonlinear physiology, with the
//! trial's cohorts and a 5% meter), where MSG's `beta` is not a parameter of the patient: the
//! reference there is the insulin effect that ICUMM's equations give at the window's mean true
//! glucose, `beta_eff = 1000 S_I G / (V_I n)` (mg/dL/h per U/h; the steady state of insulin
//! action, without endogenous secretion). It is a reference, not a truth: its spread within a
//! day (through `G`) is part of both fits' error.
//!
//! The prior is learned as the `prior` command learns it, from the full-day fits of a separate
//! cohort (its own seed), never from the patients evaluated. Each evaluated day is then cut to
//! its last 3, 6, 12 and 24 hours and fitted both ways. Run with `--nocapture` for the table the
//! README shows.

use glycemic_cds::model::{EventGrid, FitSettings, FitWarning, Observation, Params, PatientData, Prior, fit};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use glycemic_cds::sim::cohort::{CohortSettings, generate};
use glycemic_cds::sim::icumm::VirtualPatient;
use glycemic_cds::units::nutrition_mg_dl_per_h;

use crate::msg_sim::{insulin_value, nutrition_value, schedule, simulate};

/// The population: means and standard deviations of `(ln G_b, ln gamma, ln beta, ln sigma)`.
const POPULATION: [(f64, f64); 4] = [(4.94, 0.15), (0.0, 0.4), (2.71, 0.6), (2.30, 0.27)];

fn draw(rng: &mut ChaCha8Rng) -> Params {
    let u: Vec<f64> = POPULATION.iter().map(|&(m, s)| Normal::new(m, s).unwrap().sample(rng)).collect();
    Params {
        basal_glucose_mg_dl: u[0].exp(),
        gamma_per_h: u[1].exp(),
        beta_mg_dl_per_u: u[2].exp(),
        sigma_mg_dl: u[3].exp(),
    }
}

/// One simulated day: the truth and the hourly data.
fn day(seed: u64, k: u64) -> (Params, PatientData) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(1_000_003).wrapping_add(k));
    let truth = draw(&mut rng);
    // Insulin at a rate near what holds this patient's glucose, changed every 2-5 h.
    let insulin = schedule(&mut rng, 24.0, (2.0, 5.0), insulin_value);
    let nutrition = schedule(&mut rng, 24.0, (4.0, 10.0), nutrition_value);
    let times: Vec<f64> = (0..=24).map(f64::from).collect();
    let g0 = rng.random_range(140.0..260.0);
    let data = simulate(&mut rng, &truth, g0, &times, &insulin, &nutrition);
    (truth, data)
}

/// The last `hours` of a day.
fn last_hours(data: &PatientData, hours: f64) -> PatientData {
    PatientData {
        glucose: data.glucose.iter().filter(|o| o.t_h >= 24.0 - hours - 1e-9).copied().collect::<Vec<Observation>>(),
        ..data.clone()
    }
}

fn logs(p: &Params) -> [f64; 4] {
    [p.basal_glucose_mg_dl.ln(), p.gamma_per_h.ln(), p.beta_mg_dl_per_u.ln(), p.sigma_mg_dl.ln()]
}

/// The prior from the full days of a separate cohort, by the `prior` command's rule: converged
/// fits with no parameter at a bound, one per patient here.
fn learned_prior(seed: u64, patients: u64) -> Prior {
    let names: Vec<String> = (0..patients).map(|k| format!("train-{k}")).collect();
    let samples: Vec<(&str, [f64; 4])> = (0..patients)
        .filter_map(|k| {
            let (_, data) = day(seed, k);
            let f = fit(&EventGrid::new(&data), &FitSettings::default()).ok()?;
            let at_bound = f.warnings.iter().any(|w| matches!(w, FitWarning::AtBound { .. }));
            (f.converged && !at_bound).then(|| (names[k as usize].as_str(), logs(&f.params)))
        })
        .collect();
    Prior::learn(samples).unwrap().prior
}

/// A day of ICUMM patients: `(window data with hourly BG, true glucose every 5 min, beta_eff
/// factor)` for each patient of a trial cohort.
fn icumm_days(seed: u64, patients: usize) -> Vec<(PatientData, Vec<Observation>, f64)> {
    let cohort = generate(CohortSettings {
        patients,
        groups: 20,
        seed,
        meter_cv: 0.05,
        si_drift: 0.0,
        counter_regulation_per_min: 0.0,
    });
    cohort
        .patients
        .iter()
        .map(|spec| {
            let s = &cohort.schedules[spec.group];
            let p = &spec.params;
            let insulin = glycemic_cds::model::StepFunction {
                initial: s.insulin_u_per_h.initial,
                changes: s.insulin_u_per_h.changes.iter().copied().filter(|&(t, _)| t < 24.0).collect(),
            };
            let nutrition = glycemic_cds::model::StepFunction {
                initial: nutrition_mg_dl_per_h(s.feed_ml_per_h.initial, s.carbs_g_per_l, p.weight_kg),
                changes: s
                    .feed_ml_per_h
                    .changes
                    .iter()
                    .map(|&(t, f)| (t, nutrition_mg_dl_per_h(f, s.carbs_g_per_l, p.weight_kg)))
                    .collect(),
            };
            let mut rng = ChaCha8Rng::seed_from_u64(spec.noise_seed);
            let mut patient = VirtualPatient::new(*p, spec.g0_mg_dl);
            let (mut measured, mut truth) = (Vec::new(), Vec::new());
            for step in 0..=24 * 12 {
                let t = f64::from(step) / 12.0;
                patient.advance_through(t, &insulin, &s.feed_ml_per_h, s.carbs_g_per_l);
                let g = patient.glucose_mg_dl();
                truth.push(Observation { t_h: t, glucose_mg_dl: g });
                if step % 12 == 0 {
                    let z: f64 = rand_distr::StandardNormal.sample(&mut rng);
                    measured.push(Observation { t_h: t, glucose_mg_dl: g * (1.0 + 0.05 * z) });
                }
            }
            let data = PatientData { glucose: measured, insulin_u_per_h: insulin, nutrition_mg_dl_per_h: nutrition };
            (data, truth, 1000.0 * p.si / (p.vi_l * p.n_per_min))
        })
        .collect()
}

/// The ICUMM patients' prior from full days, by the `prior` command's rule.
fn icumm_prior(seed: u64, patients: usize) -> Prior {
    let days = icumm_days(seed, patients);
    let names: Vec<String> = (0..days.len()).map(|k| format!("train-{k}")).collect();
    let samples: Vec<(&str, [f64; 4])> = days
        .iter()
        .enumerate()
        .filter_map(|(k, (data, _, _))| {
            let f = fit(&EventGrid::new(data), &FitSettings::default()).ok()?;
            let at_bound = f.warnings.iter().any(|w| matches!(w, FitWarning::AtBound { .. }));
            (f.converged && !at_bound).then(|| (names[k].as_str(), logs(&f.params)))
        })
        .collect();
    Prior::learn(samples).unwrap().prior
}

fn icumm_recovery(prior: &Prior, seed: u64, patients: usize) -> Recovery {
    let map_settings = FitSettings { prior: Some(*prior), ..FitSettings::default() };
    let days = icumm_days(seed, patients);
    [3.0, 6.0, 12.0, 24.0]
        .into_iter()
        .map(|hours| {
            let (mut mle, mut map) = (Vec::new(), Vec::new());
            for (data, truth, factor) in &days {
                let grid = EventGrid::new(&last_hours(data, hours));
                let (Ok(a), Ok(b)) = (fit(&grid, &FitSettings::default()), fit(&grid, &map_settings)) else {
                    continue;
                };
                let inside: Vec<f64> =
                    truth.iter().filter(|o| o.t_h >= 24.0 - hours - 1e-9).map(|o| o.glucose_mg_dl).collect();
                let mean_g = inside.iter().sum::<f64>() / inside.len() as f64;
                let t = (factor * mean_g).ln();
                mle.push((a.params.beta_mg_dl_per_u.ln() - t).abs());
                map.push((b.params.beta_mg_dl_per_u.ln() - t).abs());
            }
            let n = mle.len();
            (hours, summary(mle), summary(map), n)
        })
        .collect()
}

fn print_table(title: &str, table: &Recovery) {
    println!("{title}\n");
    println!(
        "| window | windows | MLE: median abs error of ln beta | MLE: 90th percentile | MAP: median | MAP: 90th percentile |"
    );
    println!("|---|---|---|---|---|---|");
    for &(hours, (mle_med, mle_p90), (map_med, map_p90), n) in table {
        println!("| {hours:.0} h | {n} | {mle_med:.3} | {mle_p90:.3} | {map_med:.3} | {map_p90:.3} |");
    }
    println!();
}

/// Median and 90th percentile of absolute errors.
fn summary(mut errors: Vec<f64>) -> (f64, f64) {
    errors.sort_by(f64::total_cmp);
    let q = |p: f64| errors[((errors.len() - 1) as f64 * p).round() as usize];
    (q(0.5), q(0.9))
}

/// Per window length: `(hours, MLE (median, p90), MAP (median, p90), windows)`.
type Recovery = Vec<(f64, (f64, f64), (f64, f64), usize)>;

fn recovery(prior: &Prior, seed: u64, patients: u64) -> Recovery {
    let map_settings = FitSettings { prior: Some(*prior), ..FitSettings::default() };
    let days: Vec<(Params, PatientData)> = (0..patients).map(|k| day(seed, k)).collect();
    [3.0, 6.0, 12.0, 24.0]
        .into_iter()
        .map(|hours| {
            let (mut mle, mut map) = (Vec::new(), Vec::new());
            for (truth, data) in &days {
                let grid = EventGrid::new(&last_hours(data, hours));
                let (Ok(a), Ok(b)) = (fit(&grid, &FitSettings::default()), fit(&grid, &map_settings)) else {
                    continue;
                };
                let t = truth.beta_mg_dl_per_u.ln();
                mle.push((a.params.beta_mg_dl_per_u.ln() - t).abs());
                map.push((b.params.beta_mg_dl_per_u.ln() - t).abs());
            }
            let n = mle.len();
            (hours, summary(mle), summary(map), n)
        })
        .collect()
}

#[test]
fn the_prior_recovers_ln_beta_better_than_the_mle_on_short_windows_and_no_worse_on_a_day() {
    let prior = learned_prior(7001, 300);
    let table = recovery(&prior, 7002, 300);
    print_table("MSG patients (truth: the parameters simulated)", &table);
    assert_map_beats_mle(&table);
}

/// The aim on a recovery table: nearly every window fitted; MAP's median and 90th
/// percentile below the MLE's on windows under 24 h, and no worse on a full day.
fn assert_map_beats_mle(table: &Recovery) {
    for &(hours, (mle_med, mle_p90), (map_med, map_p90), n) in table {
        assert!(n >= 290, "{hours} h: only {n} windows could be fitted");
        if hours < 24.0 {
            assert!(map_med < mle_med, "{hours} h: MAP median {map_med} not below MLE {mle_med}");
            assert!(map_p90 < mle_p90, "{hours} h: MAP p90 {map_p90} not below MLE {mle_p90}");
        } else {
            assert!(map_med <= mle_med, "24 h: MAP median {map_med} worse than MLE {mle_med}");
            assert!(map_p90 <= mle_p90, "24 h: MAP p90 {map_p90} worse than MLE {mle_p90}");
        }
    }
}

#[test]
fn on_icumm_patients_the_prior_brings_short_windows_nearer_the_physiology() {
    let prior = icumm_prior(7003, 300);
    let table = icumm_recovery(&prior, 7004, 300);
    print_table("ICUMM patients (reference: beta_eff at the window's mean true glucose)", &table);
    assert_map_beats_mle(&table);
}

/// The MAP fit scans 20 values of gamma (`FitSettings::map_gamma_grid_points`) where the MLE
/// scans 48: on every short and full window of both kinds of patients (2,000 windows, seeds
/// that chose nothing), the mode it finds is as good, in the posterior computed directly, as the
/// one a 192-point scan finds. Measured when choosing: 16 points missed one window of these by
/// 396 nats (another basin); 24 missed one of a first sample (seeds 7005-7006) by 0.09.
#[test]
fn a_coarse_scan_finds_the_mode_of_a_fine_one() {
    use glycemic_cds::model::neg_log_likelihood;
    let cases: Vec<(Prior, Vec<PatientData>)> = vec![
        (learned_prior(7001, 300), (0..250).map(|k| day(7007, k).1).collect()),
        (icumm_prior(7003, 300), icumm_days(7008, 250).into_iter().map(|d| d.0).collect()),
    ];
    let (mut windows, mut worse, mut worst) = (0, 0, 0.0f64);
    for (prior, days) in &cases {
        let coarse = FitSettings { prior: Some(*prior), ..FitSettings::default() };
        let fine = FitSettings { map_gamma_grid_points: 192, ..coarse };
        let posterior = |data: &PatientData, p: &Params| {
            neg_log_likelihood(&EventGrid::new(data), p) + prior.neg_log_density(&logs(p))
        };
        for data in days {
            for hours in [3.0, 6.0, 12.0, 24.0] {
                let cut = last_hours(data, hours);
                let grid = EventGrid::new(&cut);
                let (a, b) = (fit(&grid, &coarse).unwrap(), fit(&grid, &fine).unwrap());
                let gap = posterior(&cut, &a.params) - posterior(&cut, &b.params);
                windows += 1;
                worst = worst.max(gap);
                if gap > 1e-6 {
                    worse += 1;
                }
            }
        }
    }
    println!(
        "coarse scan: {worse} of {windows} windows above the fine scan's mode by more than 1e-6 (worst {worst:.2e})"
    );
    assert_eq!(worse, 0, "worst gap {worst}");
}
