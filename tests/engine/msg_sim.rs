//! Exact simulation from the MSG model, for recovery tests: the process is sampled on the event
//! grid from its Gaussian transition, so there is no discretisation error.

use glycemic_cds::model::{Observation, Params, PatientData, StepFunction, step};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// A random piecewise-constant schedule on `[0, horizon_h)`: segments of `seg_h` hours, values
/// drawn by `value`.
pub fn schedule(
    rng: &mut ChaCha8Rng,
    horizon_h: f64,
    seg_h: (f64, f64),
    mut value: impl FnMut(&mut ChaCha8Rng) -> f64,
) -> StepFunction {
    let mut f = StepFunction { initial: value(rng), changes: Vec::new() };
    let mut t = rng.random_range(seg_h.0..seg_h.1);
    while t < horizon_h {
        f.changes.push((t, value(rng)));
        t += rng.random_range(seg_h.0..seg_h.1);
    }
    f
}

/// Simulates glucose at `times_h` (increasing, the first is the start) from `g0_mg_dl`.
pub fn simulate(
    rng: &mut ChaCha8Rng,
    p: &Params,
    g0_mg_dl: f64,
    times_h: &[f64],
    insulin: &StepFunction,
    nutrition: &StepFunction,
) -> PatientData {
    let mut cuts: Vec<f64> = times_h.to_vec();
    let (t0, t1) = (times_h[0], *times_h.last().unwrap());
    cuts.extend(insulin.change_times_between(t0, t1));
    cuts.extend(nutrition.change_times_between(t0, t1));
    cuts.sort_by(f64::total_cmp);
    cuts.dedup();
    let mut g = g0_mg_dl;
    let mut glucose = vec![Observation { t_h: t0, glucose_mg_dl: g }];
    let mut next_obs = 1;
    for w in cuts.windows(2) {
        let (left, right) = (w[0], w[1]);
        let (mean, var) = step(p, g, 0.0, nutrition.value_at(left), insulin.value_at(left), right - left);
        let z: f64 = StandardNormal.sample(rng);
        g = mean + var.sqrt() * z;
        if next_obs < times_h.len() && (right - times_h[next_obs]).abs() < 1e-12 {
            glucose.push(Observation { t_h: right, glucose_mg_dl: g });
            next_obs += 1;
        }
    }
    PatientData { glucose, insulin_u_per_h: insulin.clone(), nutrition_mg_dl_per_h: nutrition.clone() }
}

/// Feed rates typical of an ICU (mg/dL/h for a 70 kg patient): stopped, reduced or at goal.
pub fn nutrition_value(rng: &mut ChaCha8Rng) -> f64 {
    [0.0, 40.0, 60.0, 75.0, 90.0][rng.random_range(0..5)]
}

/// IV insulin rates (U/h) on a 0.5 U/h grid up to 8 U/h.
pub fn insulin_value(rng: &mut ChaCha8Rng) -> f64 {
    0.5 * rng.random_range(0..=16) as f64
}

/// The log-parameters in the prior's order, `(ln G_b, ln gamma, ln beta, ln sigma)`.
pub fn log_params(p: &Params) -> nalgebra::Vector4<f64> {
    nalgebra::Vector4::new(p.basal_glucose_mg_dl.ln(), p.gamma_per_h.ln(), p.beta_mg_dl_per_u.ln(), p.sigma_mg_dl.ln())
}

/// The parameters of log-parameters in the prior's order.
pub fn params_of_logs(x: &nalgebra::Vector4<f64>) -> Params {
    Params {
        basal_glucose_mg_dl: x[0].exp(),
        gamma_per_h: x[1].exp(),
        beta_mg_dl_per_u: x[2].exp(),
        sigma_mg_dl: x[3].exp(),
    }
}
