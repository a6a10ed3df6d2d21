//! Virtual cohorts: the paper's Algorithm 1 (data generation for the simulated experiment).
//!
//! `M` input schedules (nutrition over both windows, insulin over the training window), each
//! given to `N / M` patients; every patient an independent uniform draw of the ICUMM
//! parameters, a starting glucose and its own BG measurement times over the training window.
//! Everything comes from one seed: each schedule and each patient has a generator seeded from
//! the master seed and its index, so the cohort is the same on any machine and thread count.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use super::icumm::IcuParams;
use crate::model::StepFunction;

/// Length of the training (TTW) and evaluation (ETW) windows (h).
pub use crate::window::WINDOW_H;

/// The stress knobs and the cohort's size.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CohortSettings {
    /// Virtual patients.
    pub patients: usize,
    /// Input schedules (groups).
    pub groups: usize,
    /// Master seed.
    pub seed: u64,
    /// Meter noise, coefficient of variation (0 as in the paper).
    pub meter_cv: f64,
    /// Relative daily swing of insulin sensitivity (0: off).
    pub si_drift: f64,
    /// Every patient's counter-regulatory rebound below 90 mg/dL (1/min; 0: off, as in the
    /// paper): [`super::icumm::IcuParams::counter_regulation_per_min`]. Written to a summary
    /// only when on.
    #[serde(skip_serializing_if = "super::icumm::is_zero")]
    pub counter_regulation_per_min: f64,
}

/// One group's inputs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Schedule {
    /// Feed rate (mL/h) over both windows.
    pub feed_ml_per_h: StepFunction,
    /// The formula's carbohydrate (g/L).
    pub carbs_g_per_l: f64,
    /// Insulin (U/h) over the training window.
    pub insulin_u_per_h: StepFunction,
}

/// One virtual patient.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PatientSpec {
    /// Index in the cohort.
    pub id: usize,
    /// Its schedule.
    pub group: usize,
    /// ICUMM parameters.
    pub params: IcuParams,
    /// Glucose at time 0 (mg/dL).
    pub g0_mg_dl: f64,
    /// BG measurement times over the training window (h).
    pub bg_times_h: Vec<f64>,
    /// Seed of this patient's meter noise.
    pub noise_seed: u64,
}

/// A cohort.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Cohort {
    /// How it was made.
    pub settings: CohortSettings,
    /// The schedules.
    pub schedules: Vec<Schedule>,
    /// The patients.
    pub patients: Vec<PatientSpec>,
}

/// A generator for stream `k` of kind `kind` under `seed` (SplitMix-style mixing).
pub fn stream(seed: u64, kind: u64, k: u64) -> ChaCha8Rng {
    let mut z = seed ^ kind.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ k.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ChaCha8Rng::seed_from_u64(z ^ (z >> 31))
}

/// A nutrition schedule over `hours`: goal 40-80 mL/h; segments of 1-12 h, each at the goal
/// (60%), at 50-90% of it (25%) or stopped (15%); one formula of 140, 169, 203 or 216 g/L.
pub fn nutrition(rng: &mut ChaCha8Rng, hours: f64) -> (StepFunction, f64) {
    let goal = rng.random_range(40.0..=80.0_f64).round();
    let segment = |rng: &mut ChaCha8Rng| {
        let u: f64 = rng.random();
        if u < 0.60 {
            goal
        } else if u < 0.85 {
            (goal * rng.random_range(0.5..=0.9) / 5.0).round() * 5.0
        } else {
            0.0
        }
    };
    let mut f = StepFunction { initial: segment(rng), changes: Vec::new() };
    let mut t = rng.random_range(1.0..=12.0);
    while t < hours {
        f.changes.push((round_min(t), segment(rng)));
        t += rng.random_range(1.0..=12.0);
    }
    let carbs = [140.0, 169.0, 203.0, 216.0][rng.random_range(0..4)];
    (f, carbs)
}

/// Insulin over the training window: segments of 1-4 h at 0.5-8 U/h (0.1 U/h steps), with at
/// least two different rates.
fn insulin(rng: &mut ChaCha8Rng) -> StepFunction {
    loop {
        let rate = |rng: &mut ChaCha8Rng| (rng.random_range(0.5..=8.0_f64) * 10.0).round() / 10.0;
        let mut f = StepFunction { initial: rate(rng), changes: Vec::new() };
        let mut t = rng.random_range(1.0..=4.0);
        while t < WINDOW_H {
            f.changes.push((round_min(t), rate(rng)));
            t += rng.random_range(1.0..=4.0);
        }
        if f.changes.iter().any(|&(_, r)| (r - f.initial).abs() > 1e-9) {
            return f;
        }
    }
}

/// BG times over the training window: the first at 0, then intervals from the mixture 35%
/// N(60, 10), 55% N(120, 20), 10% N(210, 40) minutes, never under 15.
fn bg_times(rng: &mut ChaCha8Rng) -> Vec<f64> {
    let mixture = [(0.35, 60.0, 10.0), (0.55, 120.0, 20.0), (0.10, 210.0, 40.0)];
    let mut times = vec![0.0];
    loop {
        let u: f64 = rng.random();
        let mut acc = 0.0;
        let &(_, mean, sd) = mixture
            .iter()
            .find(|(w, _, _)| {
                acc += w;
                u < acc
            })
            .unwrap_or(&mixture[2]);
        let drawn: f64 = Normal::new(mean, sd).map(|n| n.sample(rng)).unwrap_or(mean);
        let minutes = drawn.max(15.0);
        let t = times.last().copied().unwrap_or(0.0) + minutes.round() / 60.0;
        if t >= WINDOW_H {
            return times;
        }
        times.push(t);
    }
}

/// Times on a whole-minute grid, so that printed times are exact.
fn round_min(t_h: f64) -> f64 {
    (t_h * 60.0).round() / 60.0
}

/// Generates a cohort.
pub fn generate(settings: CohortSettings) -> Cohort {
    let groups = settings.groups.max(1);
    let schedules = (0..groups)
        .map(|g| {
            let mut rng = stream(settings.seed, 1, g as u64);
            let (feed_ml_per_h, carbs_g_per_l) = nutrition(&mut rng, 2.0 * WINDOW_H);
            Schedule { feed_ml_per_h, carbs_g_per_l, insulin_u_per_h: insulin(&mut rng) }
        })
        .collect();
    let patients = (0..settings.patients)
        .map(|id| {
            let mut rng = stream(settings.seed, 2, id as u64);
            PatientSpec {
                id,
                group: id % groups,
                params: IcuParams {
                    counter_regulation_per_min: settings.counter_regulation_per_min,
                    ..IcuParams::draw(&mut rng, settings.si_drift)
                },
                g0_mg_dl: rng.random_range(150.0..=250.0),
                bg_times_h: bg_times(&mut rng),
                noise_seed: rng.random(),
            }
        })
        .collect();
    Cohort { settings, schedules, patients }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> CohortSettings {
        CohortSettings {
            patients: 200,
            groups: 20,
            seed: 7,
            meter_cv: 0.0,
            si_drift: 0.0,
            counter_regulation_per_min: 0.0,
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_cohort_and_another_seed_another() {
        let a = generate(settings());
        assert_eq!(a, generate(settings()));
        assert_ne!(a.patients[0], generate(CohortSettings { seed: 8, ..settings() }).patients[0]);
    }

    #[test]
    fn schedules_and_measurement_times_follow_algorithm_1() {
        let c = generate(settings());
        assert_eq!(c.schedules.len(), 20);
        for g in 0..20 {
            assert_eq!(c.patients.iter().filter(|p| p.group == g).count(), 10, "N/M patients per group");
        }
        for s in &c.schedules {
            let rates: Vec<f64> = std::iter::once(s.insulin_u_per_h.initial)
                .chain(s.insulin_u_per_h.changes.iter().map(|c| c.1))
                .collect();
            assert!(rates.iter().all(|r| (0.5..=8.0).contains(r)));
            assert!(rates.iter().any(|r| (r - rates[0]).abs() > 1e-9), "two different rates");
            assert!(s.insulin_u_per_h.changes.iter().all(|c| c.0 < WINDOW_H));
            assert!([140.0, 169.0, 203.0, 216.0].iter().any(|c| (c - s.carbs_g_per_l).abs() < 1e-9));
            let last = s.feed_ml_per_h.changes.last().map_or(0.0, |c| c.0);
            assert!(last < 2.0 * WINDOW_H);
        }
        for p in &c.patients {
            assert!((p.bg_times_h[0]).abs() < 1e-12);
            assert!(p.bg_times_h.windows(2).all(|w| w[1] - w[0] >= 15.0 / 60.0 - 1e-9));
            assert!(*p.bg_times_h.last().unwrap() < WINDOW_H);
            assert!((150.0..=250.0).contains(&p.g0_mg_dl));
        }
        // About 12-14 BG values a day on average for this mixture (mean interval ~ 110 min).
        let mean_n = c.patients.iter().map(|p| p.bg_times_h.len()).sum::<usize>() as f64 / 200.0;
        assert!((10.0..=16.0).contains(&mean_n), "{mean_n}");
    }
}
