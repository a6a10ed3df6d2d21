//! Numerical truth of the MSG model: the O(K) likelihood against a dense multivariate normal,
//! simulation recovery on 7 days of data, and optimality of the fit on 24 h windows.

use crate::msg_sim::{insulin_value, nutrition_value, schedule, simulate};
use glycemic_cds::model::{Bounds, EventGrid, FitSettings, Params, PatientData, fit, neg_log_likelihood, step};
use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The likelihood of `y_1..y_K` given `y_0` as one (K)-dimensional normal, by Cholesky.
///
/// Mean: the deterministic MSG mean from `y_0` through every segment. Covariance: with
/// `V_j = sigma^2 (1 - exp(-2 gamma (t_j - t_0)))`, `Cov(y_j, y_k) = V_j exp(-gamma (t_k - t_j))`
/// for `j <= k`.
fn dense_nll(data: &PatientData, p: &Params) -> f64 {
    let y = &data.glucose;
    let k = y.len() - 1;
    let grid = EventGrid::new(data);
    let mut mu = Vec::with_capacity(k);
    let mut m = y[0].glucose_mg_dl;
    for interval in &grid.intervals {
        for s in grid.interval_segments(interval) {
            m = step(p, m, 0.0, s.d_mg_dl_per_h, s.i_u_per_h, s.h).0;
        }
        mu.push(m);
    }
    let t0 = y[0].t_h;
    let g = p.gamma_per_h;
    let var = |j: usize| p.sigma_mg_dl.powi(2) * -(-2.0 * g * (y[j].t_h - t0)).exp_m1();
    let cov = DMatrix::from_fn(k, k, |a, b| {
        let (j, l) = (a.min(b) + 1, a.max(b) + 1);
        var(j) * (-g * (y[l].t_h - y[j].t_h)).exp()
    });
    let r = DVector::from_fn(k, |a, _| y[a + 1].glucose_mg_dl - mu[a]);
    let chol = cov.cholesky().expect("covariance is positive definite");
    let ln_det: f64 = 2.0 * chol.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
    let z = chol.l().solve_lower_triangular(&r).unwrap();
    0.5 * (k as f64 * (2.0 * std::f64::consts::PI).ln() + ln_det + z.norm_squared())
}

fn random_params(rng: &mut ChaCha8Rng) -> Params {
    Params {
        basal_glucose_mg_dl: rng.random_range(80.0..220.0),
        gamma_per_h: (rng.random_range((0.05f64).ln()..(3.0f64).ln())).exp(),
        sigma_mg_dl: rng.random_range(5.0..50.0),
        beta_mg_dl_per_u: rng.random_range(1.0..40.0),
    }
}

/// A day of ICU-like data: BG every 1-3 h (sometimes 15 min), insulin and feed changes.
fn random_day(rng: &mut ChaCha8Rng, p: &Params) -> PatientData {
    let mut times = vec![0.0];
    while *times.last().unwrap() < 23.0 {
        let dt = if rng.random_bool(0.15) { 0.25 } else { rng.random_range(1.0..3.0) };
        times.push(times.last().unwrap() + dt);
    }
    let insulin = schedule(rng, 24.0, (1.0, 5.0), insulin_value);
    let nutrition = schedule(rng, 24.0, (3.0, 10.0), nutrition_value);
    let g0 = rng.random_range(120.0..250.0);
    simulate(rng, p, g0, &times, &insulin, &nutrition)
}

#[test]
fn the_o_k_likelihood_equals_the_dense_multivariate_normal() {
    let mut rng = ChaCha8Rng::seed_from_u64(20261212);
    for _ in 0..200 {
        let truth = random_params(&mut rng);
        let data = random_day(&mut rng, &truth);
        let grid = EventGrid::new(&data);
        // At the truth and at another point of the parameter space.
        for p in [truth, random_params(&mut rng)] {
            let fast = neg_log_likelihood(&grid, &p);
            let dense = dense_nll(&data, &p);
            assert!((fast - dense).abs() <= 1e-9 * dense.abs().max(1.0), "O(K) {fast} vs dense {dense} at {p:?}");
        }
    }
}

/// The recovery experiment's truth: an ICU-like patient (fits of the example windows give
/// gamma near 1/h, sigma near 10 mg/dL and beta 10-20 mg/dL per U).
const RECOVERY_TRUTH: Params =
    Params { basal_glucose_mg_dl: 140.0, gamma_per_h: 0.8, sigma_mg_dl: 12.0, beta_mg_dl_per_u: 12.0 };

/// Relative errors (G_b, gamma, sigma, beta) of the fit on 7 days of hourly BG simulated from
/// the truth, with insulin changed every 1-4 h and feeds every 4-12 h.
fn recovery_errors(seed: u64) -> [f64; 4] {
    let truth = RECOVERY_TRUTH;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let times: Vec<f64> = (0..=168).map(f64::from).collect();
    let insulin = schedule(&mut rng, 168.0, (1.0, 4.0), insulin_value);
    let nutrition = schedule(&mut rng, 168.0, (4.0, 12.0), nutrition_value);
    let data = simulate(&mut rng, &truth, 180.0, &times, &insulin, &nutrition);
    let f = fit(&EventGrid::new(&data), &FitSettings::default()).unwrap();
    assert!(f.converged, "seed {seed}");
    let p = f.params;
    [
        p.basal_glucose_mg_dl / truth.basal_glucose_mg_dl - 1.0,
        p.gamma_per_h / truth.gamma_per_h - 1.0,
        p.sigma_mg_dl / truth.sigma_mg_dl - 1.0,
        p.beta_mg_dl_per_u / truth.beta_mg_dl_per_u - 1.0,
    ]
}

#[test]
fn seven_days_of_hourly_data_recover_every_parameter_within_10_percent() {
    // Seeds fixed before the first run. With 168 residuals the sampling SD of sigma-hat alone is
    // 1/sqrt(2 x 168) = 5.5%, so no estimator puts every dataset within 10%; the next test
    // checks the estimator over many datasets.
    for seed in [1, 2, 3] {
        let e = recovery_errors(seed);
        for (name, err) in ["G_b", "gamma", "sigma", "beta"].iter().zip(e) {
            assert!(err.abs() <= 0.10, "seed {seed}: {name} off by {:.1}%", 100.0 * err);
        }
    }
}

#[test]
fn over_many_7_day_datasets_the_fit_is_unbiased_and_mostly_within_10_percent() {
    // Measured over 300 datasets (seeds 1000-1299): 87% have all four within 10%; biases
    // +0.2% (G_b), +0.7% (gamma), -0.6% (sigma), +0.4% (beta); SDs 2.6%, 4.0%, 5.3%, 5.1%.
    let errors: Vec<[f64; 4]> = (500..560).map(recovery_errors).collect();
    let n = errors.len() as f64;
    let within = errors.iter().filter(|e| e.iter().all(|x| x.abs() <= 0.10)).count() as f64 / n;
    assert!(within >= 0.75, "only {:.0}% of datasets within 10%", 100.0 * within);
    for (k, name) in ["G_b", "gamma", "sigma", "beta"].iter().enumerate() {
        let mean = errors.iter().map(|e| e[k]).sum::<f64>() / n;
        let rms = (errors.iter().map(|e| e[k] * e[k]).sum::<f64>() / n).sqrt();
        assert!(mean.abs() < 0.03, "{name}: bias {:.1}%", 100.0 * mean);
        assert!(rms < 0.08, "{name}: RMS error {:.1}%", 100.0 * rms);
    }
}

/// The best NLL over a brute-force search independent of the fit's algebra: a grid over
/// (ln gamma, beta), with `G_b` and `sigma` solved exactly from the direct likelihood (for fixed
/// gamma and beta, `NLL = C + K ln sigma + S(G_b) / (2 sigma^2)` with `S` quadratic in `G_b`, read
/// off three evaluations at sigma = 1 and one at sigma = 2), then two finer grids around the best.
fn brute_force_nll(grid: &EventGrid, bounds: &Bounds) -> f64 {
    let k = grid.intervals.len() as f64;
    let profile = |gamma: f64, beta: f64| -> f64 {
        let nll = |basal: f64, sigma: f64| {
            neg_log_likelihood(
                grid,
                &Params { basal_glucose_mg_dl: basal, gamma_per_h: gamma, sigma_mg_dl: sigma, beta_mg_dl_per_u: beta },
            )
        };
        // S(G_b) = 2 (NLL(G_b, 1) - C); C from the sigma = 1 and sigma = 2 values at G_b = 0.
        let (n1, n2) = (nll(0.0, 1.0), nll(0.0, 2.0));
        let s0 = (n1 - n2 + k * 2f64.ln()) * 8.0 / 3.0;
        let c = n1 - s0 / 2.0;
        let s_at = |basal: f64| 2.0 * (nll(basal, 1.0) - c);
        let (sa, sb, sc) = (s0, s_at(100.0), s_at(200.0));
        // Parabola through (0, sa), (100, sb), (200, sc).
        let curv = (sa - 2.0 * sb + sc) / (2.0 * 100.0 * 100.0);
        let slope = (sc - sa) / 200.0 - curv * 200.0;
        let (lo, hi) = bounds.basal_glucose_mg_dl;
        let basal = if curv > 0.0 { (-slope / (2.0 * curv)).clamp(lo, hi) } else { lo };
        let s = s_at(basal).max(0.0);
        let sigma = (s / k).sqrt().clamp(bounds.sigma_mg_dl.0, bounds.sigma_mg_dl.1);
        nll(basal, sigma)
    };
    let (mut lg_lo, mut lg_hi) = (bounds.gamma_per_h.0.ln(), bounds.gamma_per_h.1.ln());
    let (mut b_lo, mut b_hi) = bounds.beta_mg_dl_per_u;
    let mut best = (f64::INFINITY, 0.0, 0.0);
    for n in [160usize, 40, 40] {
        for i in 0..n {
            for j in 0..n {
                let lg = lg_lo + (lg_hi - lg_lo) * i as f64 / (n - 1) as f64;
                let beta = b_lo + (b_hi - b_lo) * j as f64 / (n - 1) as f64;
                let v = profile(lg.exp(), beta);
                if v < best.0 {
                    best = (v, lg, beta);
                }
            }
        }
        let (dl, db) = (2.0 * (lg_hi - lg_lo) / (n - 1) as f64, 2.0 * (b_hi - b_lo) / (n - 1) as f64);
        lg_lo = (best.1 - dl).max(bounds.gamma_per_h.0.ln());
        lg_hi = (best.1 + dl).min(bounds.gamma_per_h.1.ln());
        b_lo = (best.2 - db).max(bounds.beta_mg_dl_per_u.0);
        b_hi = (best.2 + db).min(bounds.beta_mg_dl_per_u.1);
    }
    best.0
}

#[test]
fn on_24_h_windows_the_fit_beats_the_truth_and_matches_a_brute_force_search() {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let bounds = Bounds::default();
    for case in 0..12 {
        let truth = random_params(&mut rng);
        let data = random_day(&mut rng, &truth);
        let grid = EventGrid::new(&data);
        let f = fit(&grid, &bounds.into()).unwrap();
        let at_truth = neg_log_likelihood(&grid, &truth);
        assert!(
            f.neg_log_likelihood <= at_truth + 1e-9,
            "case {case}: fit {} worse than truth {at_truth}",
            f.neg_log_likelihood
        );
        let brute = brute_force_nll(&grid, &bounds);
        assert!(
            f.neg_log_likelihood <= brute + 1e-6,
            "case {case}: fit {} worse than brute force {brute} ({:?})",
            f.neg_log_likelihood,
            f.params
        );
    }
}

/// The README's recovery figures: `cargo test --release --test engine model_numerics:: -- --ignored --nocapture`.
#[test]
#[ignore = "a measurement, not a check: prints the recovery statistics over 300 datasets"]
fn recovery_statistics_over_300_datasets() {
    let errors: Vec<[f64; 4]> = (1000..1300).map(recovery_errors).collect();
    let n = errors.len() as f64;
    let within = errors.iter().filter(|e| e.iter().all(|x| x.abs() <= 0.10)).count();
    println!("{within} of {} datasets have all four parameters within 10%", errors.len());
    for (k, name) in ["G_b", "gamma", "sigma", "beta"].iter().enumerate() {
        let mean = errors.iter().map(|e| e[k]).sum::<f64>() / n;
        let sd = (errors.iter().map(|e| (e[k] - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        println!("{name}: bias {:+.1}%, SD {:.1}%", 100.0 * mean, 100.0 * sd);
        assert!(mean.abs() < 0.03, "{name} biased by {:+.1}%", 100.0 * mean);
    }
    // The README reports 87%; the measurement holds it to at least 85%.
    assert!(within as f64 / n >= 0.85, "{within} of {n} within 10%");
}

/// The recorded fit is reproducible from the record: the negative log-likelihood at the
/// recorded (rounded) parameters equals the recorded one within 1e-3 of its size, or 0.005.
fn reproduced(recorded_nll: f64, recomputed: f64) -> bool {
    (recorded_nll - recomputed).abs() <= (1e-3 * recorded_nll.abs()).max(0.005)
}

#[test]
fn every_recorded_fit_of_the_corpus_is_reproduced_from_its_recorded_parameters() {
    use glycemic_cds::service::{Engine, advise};
    use glycemic_cds::wire::{ParamsSection, precision, round_to};
    let engine = Engine::new(glycemic_cds::protocol::Charts::shipped(), Default::default());
    // The example windows, through the service's own path: the record as stored.
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("examples");
    let mut bodies: Vec<Vec<u8>> = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        match path.extension().and_then(|e| e.to_str()) {
            Some("json") => bodies.push(std::fs::read(&path).unwrap()),
            Some("jsonl") => bodies.extend(
                std::fs::read_to_string(&path)
                    .unwrap()
                    .lines()
                    .filter(|l| !l.trim().is_empty())
                    .map(|l| l.as_bytes().to_vec()),
            ),
            _ => {}
        }
    }
    let mut checked = 0;
    for body in &bodies {
        // windows.jsonl holds refused windows too (for the command's exit codes).
        let Ok(advised) = advise(&engine, body, None) else { continue };
        let Some(model) = &advised.recommendation.model else { continue };
        // A followed change of basal glucose is in the record: its input is added back.
        let mut data = advised.window.data.clone();
        if let Some(c) = &model.basal_change {
            let at_h = (c.at - advised.window.decision_time).as_seconds_f64() / 3600.0;
            data.nutrition_mg_dl_per_h.add_between(f64::NEG_INFINITY, at_h, c.added_nutrition_mg_dl_per_h);
        }
        let grid = EventGrid::new(&data);
        let again = neg_log_likelihood(&grid, &model.params.params());
        assert!(reproduced(model.neg_log_likelihood, again), "{} against {again}", model.neg_log_likelihood);
        checked += 1;
    }
    assert!(checked >= 5, "{checked} example windows");
    // Simulated days, hourly (ICU charts) and every 5 minutes with little noise (CGM), where
    // rounding sigma to 0.1 mg/dL would not reproduce the fit.
    let mut rng = ChaCha8Rng::seed_from_u64(18);
    let mut worst: f64 = 0.0;
    for k in 0..300 {
        let mut p = random_params(&mut rng);
        let data = if k % 2 == 0 {
            random_day(&mut rng, &p)
        } else {
            p.sigma_mg_dl = rng.random_range(1.0..4.0);
            let times: Vec<f64> = (0..288).map(|j| j as f64 / 12.0).collect();
            let insulin = schedule(&mut rng, 24.0, (1.0, 5.0), insulin_value);
            let nutrition = schedule(&mut rng, 24.0, (3.0, 10.0), nutrition_value);
            simulate(&mut rng, &p, 160.0, &times, &insulin, &nutrition)
        };
        let grid = EventGrid::new(&data);
        let Ok(f) = fit(&grid, &FitSettings::default()) else { continue };
        let recorded_nll = round_to(f.neg_log_likelihood, precision::NEG_LOG_LIKELIHOOD);
        let again = neg_log_likelihood(&grid, &ParamsSection::of(&f.params).params());
        worst = worst.max((recorded_nll - again).abs() / recorded_nll.abs().max(1.0));
        assert!(reproduced(recorded_nll, again), "day {k}: recorded {recorded_nll}, from the record {again}");
        checked += 1;
    }
    assert!(checked > 250, "{checked} fits");
    eprintln!("{checked} fits reproduced; worst relative gap {worst:.2e}");
}
