//! A need for insulin that changed within the window (`docs/design/clinical-rules.md`, "A need
//! that rose"): one basal glucose fitted to 24 h cannot follow a patient whose glucose has run
//! 100 mg/dL higher since a steroid dose or an infection. The fit follows such a change by
//! finding its time among the readings and refitting from it.
//!
//! At a given `gamma` the likelihood is a weighted least-squares problem in `(G_b, beta)`
//! ([`super::Sums`]); a basal glucose that steps at reading `j` makes it one in
//! `(G_b before, G_b after, beta)`, solved exactly for each candidate reading and each `gamma` of
//! a scan. The best step is kept when twice the fall of the negative log-likelihood (both
//! profiled over `sigma` and `gamma`) clears [`ChangeRule::statistic`], the step is at least
//! [`ChangeRule::min_step_mg_dl`] and BG is high now (the gates of [`ChangeRule`]). Then the
//! window's nutrition before the step carries `gamma (G_b before - G_b after)` more (a basal
//! step is exactly an added input), and the ordinary fit runs on that: its basal glucose is the
//! one since the step, and the posterior, the risk figures and the forecast all see the same
//! data. The step's own uncertainty is not carried into the risk figures.

use serde::Serialize;

use super::fit::interval_row;
use super::{EventGrid, Params, PatientData};

/// Which changes of basal glucose the fit follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FollowChange {
    /// One basal glucose for the whole window (the paper's fit).
    Off,
    /// A rise of basal glucose is followed (a need that rose); a fall is not, so the fit never
    /// lowers the insulin for a change it found.
    #[default]
    Rise,
    /// Rises and falls alike.
    Both,
}

/// When a change is believed.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ChangeRule {
    /// Which directions are followed.
    pub follow: FollowChange,
    /// The likelihood ratio a step must reach: a search over the candidate times and `gamma`,
    /// so well above the 3.8 of a single test. Measured on MSG courses without a change
    /// (`tests` below): 95% of them stay under 11.4 and 99% under 14.4; a step of 120 mg/dL
    /// reaches 13.2 in three of four.
    pub statistic: f64,
    /// The smallest step of basal glucose followed (mg/dL).
    pub min_step_mg_dl: f64,
    /// Readings at least this many hours before the decision may start a change (h).
    pub earliest_h: f64,
    /// Readings from the change on, the change's own included.
    pub min_readings_after: usize,
    /// Intervals before the change.
    pub min_intervals_before: usize,
    /// The change is followed only while BG is high: the last two readings at least this
    /// (mg/dL), the latest not below the one before (the state in which the chart is the
    /// model's floor). At 200 with the latest reading alone, the 1,000-patient drift trial
    /// gained a patient below 70 (`docs/results/2026-12-25-fit-follows-a-rise.md`).
    pub min_latest_mg_dl: f64,
    /// ... and the latest not below the one before.
    pub not_falling: bool,
    /// ... and the readings since the change at least this far above the one-basal fit's basal
    /// glucose on average, or above the readings before the change when those are lower
    /// (mg/dL): the premise of one basal glucose is then contradicted.
    pub min_above_fit_mg_dl: f64,
}

impl Default for ChangeRule {
    fn default() -> Self {
        ChangeRule {
            follow: FollowChange::default(),
            statistic: 14.0,
            min_step_mg_dl: 30.0,
            earliest_h: 16.0,
            min_readings_after: 4,
            min_intervals_before: 4,
            min_latest_mg_dl: 250.0,
            not_falling: true,
            min_above_fit_mg_dl: 100.0,
        }
    }
}

/// A change of basal glucose the fit follows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct BasalChange {
    /// The reading the change starts at (h, on the window's axis).
    pub at_h: f64,
    /// Basal glucose before it (mg/dL).
    pub before_mg_dl: f64,
    /// Basal glucose after it (mg/dL).
    pub after_mg_dl: f64,
    /// The likelihood ratio of the step against none (both profiled over `gamma`).
    pub statistic: f64,
    /// The `gamma` the step was found at (1/h).
    pub gamma_per_h: f64,
}

impl BasalChange {
    /// The window's data with the change written into its nutrition: the input that makes one
    /// basal glucose (the one after the change) fit both sides.
    pub fn applied(&self, data: &PatientData) -> PatientData {
        let mut out = data.clone();
        out.nutrition_mg_dl_per_h.add_between(f64::NEG_INFINITY, self.at_h, self.added_nutrition_mg_dl_per_h());
        out
    }

    /// The input added before the change (mg/dL/h): `gamma (G_b before - G_b after)`.
    pub fn added_nutrition_mg_dl_per_h(&self) -> f64 {
        self.gamma_per_h * (self.before_mg_dl - self.after_mg_dl)
    }
}

/// Log-spaced values of `gamma` (1/h) the change is searched at: a one-basal fit to a course
/// whose basal stepped finds a slow `gamma` to explain the rise, so the step's own `gamma` is
/// searched too.
const GAMMA_SCAN: usize = 24;
const GAMMA_RANGE: (f64, f64) = (0.02, 5.0);

/// The best change of basal glucose in `data`, when one is believed. `grid` is `data`'s event
/// grid (one interval per pair of readings) and `params` its one-basal fit.
pub fn basal_change(data: &PatientData, grid: &EventGrid, params: &Params, rule: &ChangeRule) -> Option<BasalChange> {
    if rule.follow == FollowChange::Off || grid.intervals.len() < rule.min_intervals_before + 2 {
        return None;
    }
    // BG high at the last two readings and not falling: the state in which the chart is the
    // model's floor (S13); elsewhere one basal glucose stands.
    let [previous, latest] = match data.glucose.as_slice() {
        [.., p, l] => [p.glucose_mg_dl, l.glucose_mg_dl],
        _ => return None,
    };
    if previous < rule.min_latest_mg_dl || latest < rule.min_latest_mg_dl || (rule.not_falling && latest < previous) {
        return None;
    }
    // The premise of one basal glucose is contradicted when BG since the change has run well
    // above it, or above the readings before the change where the fit put it at a bound.
    let mean = |o: &[super::Observation]| o.iter().map(|o| o.glucose_mg_dl).sum::<f64>() / o.len() as f64;
    let high_since = |j: usize| {
        let reference = params.basal_glucose_mg_dl.min(mean(&data.glucose[..j]));
        mean(&data.glucose[j..]) >= reference + rule.min_above_fit_mg_dl
    };
    // The readings a change may start at, whatever `gamma`: none, and nothing is scanned.
    let candidate: Vec<bool> = (0..grid.intervals.len())
        .map(|j| {
            j >= rule.min_intervals_before
                && data.glucose[j].t_h >= -rule.earliest_h
                && data.glucose.len() - j >= rule.min_readings_after
                && high_since(j)
        })
        .collect();
    if !candidate.contains(&true) {
        return None;
    }
    let k = grid.intervals.len() as f64;
    // Profiled over sigma, the negative log-likelihood is sum ln w / 2 + K ln S / 2 + constants.
    let nll = |half_ln_w: f64, s: f64| half_ln_w + 0.5 * k * s.ln();
    let (ln_lo, ln_hi) = (GAMMA_RANGE.0.ln(), GAMMA_RANGE.1.ln());
    let gammas = (0..GAMMA_SCAN)
        .map(|i| (ln_lo + (ln_hi - ln_lo) * i as f64 / (GAMMA_SCAN - 1) as f64).exp())
        .chain(std::iter::once(params.gamma_per_h));
    let mut best_one = f64::INFINITY;
    let mut best: Option<(f64, BasalChange)> = None; // (nll, change)
    for gamma in gammas {
        let rows: Vec<[f64; 4]> = grid.intervals.iter().map(|i| interval_row(grid, i, gamma)).collect();
        let half_ln_w: f64 = rows.iter().map(|r| 0.5 * r[3].ln()).sum();
        let mut total = [0.0f64; 6]; // m11, m12, m22, b1, b2, zz
        for &[x1, x2, z, w] in &rows {
            add(&mut total, x1, x2, z, w);
        }
        if let Some(s) = least_squares_one(&total).filter(|s| *s > 0.0) {
            best_one = best_one.min(nll(half_ln_w, s));
        }
        let mut before = [0.0f64; 6];
        for (j, &[x1, x2, z, w]) in rows.iter().enumerate() {
            // Interval j runs from reading j to reading j + 1: a change at reading j has
            // intervals 0..j before it.
            let at_h = data.glucose[j].t_h;
            if candidate[j]
                && let Some((s_two, g_before, g_after, beta)) = least_squares_two(&before, &total)
                && beta > 0.0
                && s_two > 0.0
                && g_after > 0.0
            {
                let step = g_after - g_before;
                let direction = rule.follow == FollowChange::Both || step > 0.0;
                let v = nll(half_ln_w, s_two);
                if direction && step.abs() >= rule.min_step_mg_dl && best.is_none_or(|(b, _)| v < b) {
                    let change = BasalChange {
                        at_h,
                        before_mg_dl: g_before,
                        after_mg_dl: g_after,
                        statistic: 0.0,
                        gamma_per_h: gamma,
                    };
                    best = Some((v, change));
                }
            }
            add(&mut before, x1, x2, z, w);
        }
    }
    let (v, mut change) = best?;
    change.statistic = 2.0 * (best_one - v);
    (change.statistic >= rule.statistic).then_some(change)
}

fn add(s: &mut [f64; 6], x1: f64, x2: f64, z: f64, w: f64) {
    s[0] += x1 * x1 / w;
    s[1] += x1 * x2 / w;
    s[2] += x2 * x2 / w;
    s[3] += z * x1 / w;
    s[4] += z * x2 / w;
    s[5] += z * z / w;
}

/// The least sum of squares over `(G_b, beta)`, unbounded.
fn least_squares_one(t: &[f64; 6]) -> Option<f64> {
    let m = nalgebra::Matrix2::new(t[0], t[1], t[1], t[2]);
    let b = nalgebra::Vector2::new(t[3], t[4]);
    let theta = m.cholesky()?.solve(&b);
    Some(t[5] - b.dot(&theta))
}

/// The least sum of squares over `(G_b before, G_b after, beta)` with the split's sums before
/// it: `(S, G_b before, G_b after, beta)`.
fn least_squares_two(before: &[f64; 6], total: &[f64; 6]) -> Option<(f64, f64, f64, f64)> {
    let after: [f64; 6] = std::array::from_fn(|i| total[i] - before[i]);
    let m = nalgebra::Matrix3::new(before[0], 0.0, before[1], 0.0, after[0], after[1], before[1], after[1], total[2]);
    let b = nalgebra::Vector3::new(before[3], after[3], total[4]);
    let theta = m.cholesky()?.solve(&b);
    Some((total[5] - b.dot(&theta), theta[0], theta[1], theta[2]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{FitSettings, Observation, StepFunction, fit, step};
    use rand::{SeedableRng, rngs::StdRng};
    use rand_distr::{Distribution, StandardNormal};

    /// Hourly readings of the MSG model itself over 24 h on a steady feed and drip, its basal
    /// glucose stepping from `before` to `after` at hour `at` (none when equal).
    fn course(before: f64, after: f64, at: f64, seed: u64) -> PatientData {
        let mut rng = StdRng::seed_from_u64(seed);
        let (gamma, sigma, beta) = (0.5, 15.0, 12.0);
        let insulin = StepFunction { initial: 4.0, changes: vec![(-14.0, 5.0), (-6.0, 6.0)] };
        let nutrition = StepFunction { initial: 60.0, changes: vec![(-18.0, 40.0), (-10.0, 70.0)] };
        let mut g = before;
        let mut glucose = vec![Observation { t_h: -24.0, glucose_mg_dl: g }];
        for h in 0..48 {
            let t = -24.0 + 0.5 * h as f64;
            let basal = if t < at { before } else { after };
            let p =
                Params { basal_glucose_mg_dl: basal, gamma_per_h: gamma, sigma_mg_dl: sigma, beta_mg_dl_per_u: beta };
            let (mean, var) = step(&p, g, 0.0, nutrition.value_at(t), insulin.value_at(t), 0.5);
            let e: f64 = StandardNormal.sample(&mut rng);
            g = mean + var.sqrt() * e;
            if h % 2 == 1 {
                glucose.push(Observation { t_h: t + 0.5, glucose_mg_dl: g });
            }
        }
        PatientData { glucose, insulin_u_per_h: insulin, nutrition_mg_dl_per_h: nutrition }
    }

    /// The default rule without its gates on how high BG is: the statistic alone.
    fn ungated() -> ChangeRule {
        ChangeRule {
            min_latest_mg_dl: 0.0,
            not_falling: false,
            min_above_fit_mg_dl: f64::NEG_INFINITY,
            ..ChangeRule::default()
        }
    }

    fn found_with(data: &PatientData, rule: &ChangeRule) -> Option<BasalChange> {
        let grid = EventGrid::new(data);
        let f = fit(&grid, &FitSettings::default()).unwrap();
        basal_change(data, &grid, &f.params, rule)
    }

    fn found(data: &PatientData) -> Option<BasalChange> {
        found_with(data, &ungated())
    }

    #[test]
    fn a_change_is_followed_only_while_bg_is_high() {
        // A step of 120 mg/dL to a BG near 296: followed where the last two readings are at or
        // above 250 and the latest is not the lower (about half of the courses).
        let high =
            (0..20).filter(|&s| found_with(&course(180.0, 300.0, -8.0, s), &ChangeRule::default()).is_some()).count();
        assert!(high >= 6, "followed in {high} of 20");
        // The same step from 40 to 160 mg/dL ends near 156: never followed, though the
        // statistic alone finds it.
        let low =
            (0..20).filter(|&s| found_with(&course(40.0, 160.0, -8.0, s), &ChangeRule::default()).is_some()).count();
        assert_eq!(low, 0);
        assert!((0..20).filter(|&s| found(&course(40.0, 160.0, -8.0, s)).is_some()).count() >= 10);
    }

    #[test]
    fn a_step_of_basal_glucose_is_found_near_its_time_and_size() {
        let mut hits = 0;
        for seed in 0..20 {
            let data = course(140.0, 260.0, -8.0, seed);
            if let Some(c) = found(&data) {
                hits += 1;
                assert!((-11.0..=-6.0).contains(&c.at_h), "seed {seed}: change at {} h", c.at_h);
                assert!((c.after_mg_dl - c.before_mg_dl - 120.0).abs() < 60.0, "seed {seed}: {c:?}");
            }
        }
        // At sigma 15 mg/dL and hourly readings a slow one-basal course explains part of the rise:
        // the step is found in about 70% of such courses at the default statistic.
        assert!(hits >= 12, "a step of 120 mg/dL found in {hits} of 20");
    }

    #[test]
    fn a_refit_from_the_change_recovers_the_basal_glucose_since_it() {
        let mut errors = (0.0, 0.0);
        for seed in 0..20 {
            let data = course(140.0, 260.0, -8.0, seed);
            let grid = EventGrid::new(&data);
            let one = fit(&grid, &FitSettings::default()).unwrap();
            let Some(c) = basal_change(&data, &grid, &one.params, &ungated()) else { continue };
            let followed = fit(&EventGrid::new(&c.applied(&data)), &FitSettings::default()).unwrap();
            errors.0 += (one.params.basal_glucose_mg_dl - 260.0).abs();
            errors.1 += (followed.params.basal_glucose_mg_dl - 260.0).abs();
        }
        assert!(errors.1 < 0.5 * errors.0, "basal error with one basal {} and followed {}", errors.0, errors.1);
    }

    /// The likelihood ratio's quantiles on courses with and without a step, the figures
    /// [`ChangeRule::statistic`] was set from:
    /// `cargo test --lib model::change -- --ignored --nocapture`.
    #[test]
    #[ignore = "a measurement, not a check: prints the statistic's quantiles"]
    fn the_statistic_on_courses_with_and_without_a_step() {
        for (name, before, after) in [("no change at 180", 180.0, 180.0), ("a step 140 -> 260", 140.0, 260.0)] {
            let rule = ChangeRule { statistic: f64::NEG_INFINITY, ..ungated() };
            let mut v: Vec<f64> = (0..100)
                .map(|s| found_with(&course(before, after, -8.0, 1000 + s), &rule).map_or(0.0, |c| c.statistic))
                .collect();
            v.sort_by(f64::total_cmp);
            println!("{name}: 25th {:.1}, median {:.1}, 95th {:.1}, 99th {:.1}", v[25], v[50], v[95], v[99]);
        }
    }

    #[test]
    fn without_a_change_one_is_rarely_found_and_a_fall_is_not_followed_by_default() {
        let false_alarms = (0..100).filter(|&s| found(&course(180.0, 180.0, -8.0, 1000 + s)).is_some()).count();
        // The statistic is set near the 99th percentile of courses like these without a change.
        assert!(false_alarms <= 3, "{false_alarms} of 100 courses without a change had one");
        let falls = (0..20).filter(|&s| found(&course(260.0, 140.0, -8.0, 2000 + s)).is_some()).count();
        assert!(falls <= 1, "a fall read as a rise in {falls} of 20");
    }
}
