//! The ICU Minimal Model (ICUMM): the nonlinear "reality" of the in-silico trial.
//!
//! Time is in minutes inside the model. Four states:
//!
//! ```text
//! dG/dt  = -(p1 + X) G + p1 G_b + F(t) / V_G          glucose, mg/dL
//! dX/dt  = -p2 X + p3 I1                              insulin action, 1/min
//! dI1/dt = alpha max(0, I2) - n I1 + u(t) / V_I       plasma insulin, mU/L
//! dI2/dt = beta gamma_s (G - h) - n I2                endogenous secretion drive, mU/L/min
//! ```
//!
//! with `u` (mU/min) = insulin rate (U/h) x 1000 / 60 and `F` (mg/min) = feed (mL/h) x
//! carbohydrate (g/L) / 60; a dextrose bolus of `g` grams raises `G` by `1000 g / V_G` at once.
//! `p3 = S_I p2`. A cohort may add a counter-regulatory rebound below 90 mg/dL (glucagon and
//! adrenaline raising glucose output as BG falls): `dG/dt += c max(0, 90 - G)`, `c` in 1/min
//! ([`IcuParams::counter_regulation_per_min`], 0 in the paper's trial): a physiology outside
//! MSG's family, for testing a ward's calibration (`risk-aware.md` R12). These equations are a reconstruction from the model's publications (Van Herpe
//! et al. 2006-2007) and stand here as a plausible physiology, not a validated one.
//!
//! Integration: the classical fourth-order Runge-Kutta method with a fixed step of at most
//! [`STEP_MIN`] minutes, piecewise between input changes (inputs are constant on each piece, so
//! no step straddles a change). Written by hand: it is ten lines, and a test bounds its glucose
//! error against a step a hundred times finer on 48 h scenarios.
//!
//! # References
//!
//! - T. Van Herpe et al., "An adapted physiology-based model of the ICU glucose-insulin
//!   system", 2006; "Glycemic control in the ICU: the ICU minimal model", 2007.

use rand::Rng;
use serde::Serialize;

/// Largest integration step (min). A measured choice: see the tests.
pub const STEP_MIN: f64 = 1.0;

/// One virtual patient's parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IcuParams {
    /// Body weight (kg).
    pub weight_kg: f64,
    /// Basal glucose (mg/dL).
    pub basal_glucose_mg_dl: f64,
    /// Glucose effectiveness (1/min).
    pub p1_per_min: f64,
    /// Insulin action decay (1/min).
    pub p2_per_min: f64,
    /// Insulin sensitivity `S_I = p3 / p2` ((1/min) per mU/L).
    pub si: f64,
    /// Insulin clearance (1/min).
    pub n_per_min: f64,
    /// Secretion threshold (mg/dL).
    pub h_mg_dl: f64,
    /// Secretion gain ((mU/L/min^2) per mg/dL).
    pub gamma_s: f64,
    /// Endogenous insulin delivery factor.
    pub alpha: f64,
    /// Endogenous secretion fraction.
    pub beta: f64,
    /// Glucose distribution volume (dL).
    pub vg_dl: f64,
    /// Insulin distribution volume (L).
    pub vi_l: f64,
    /// Relative amplitude of a daily swing of `S_I` (0: constant), a stress knob.
    pub si_drift: f64,
    /// Phase of that swing (rad).
    pub si_phase: f64,
    /// A step change of `S_I` for scenarios: from `.0` minutes on, `S_I` is multiplied by `.1`.
    pub si_step: Option<(f64, f64)>,
    /// The counter-regulatory rebound's gain below [`REBOUND_BELOW_MG_DL`] (1/min; 0: none).
    #[serde(skip_serializing_if = "is_zero")]
    pub counter_regulation_per_min: f64,
}

/// Below this BG the counter-regulatory rebound acts (mg/dL).
pub const REBOUND_BELOW_MG_DL: f64 = 90.0;

/// True for 0 (a setting that is off is not written).
pub(crate) fn is_zero(x: &f64) -> bool {
    x.abs() < f64::MIN_POSITIVE
}

impl IcuParams {
    /// One draw of each parameter, uniformly over its range (the paper's method).
    pub fn draw(rng: &mut impl Rng, si_drift: f64) -> Self {
        let weight_kg = rng.random_range(50.0..=120.0);
        IcuParams {
            weight_kg,
            basal_glucose_mg_dl: rng.random_range(110.0..=200.0),
            p1_per_min: rng.random_range(0.005..=0.02),
            p2_per_min: rng.random_range(0.01..=0.04),
            si: rng.random_range(5e-5..=4e-4),
            n_per_min: rng.random_range(0.1..=0.3),
            h_mg_dl: rng.random_range(80.0..=140.0),
            gamma_s: rng.random_range(0.0..=0.008),
            alpha: rng.random_range(0.5..=1.5),
            beta: rng.random_range(0.0..=1.0),
            vg_dl: rng.random_range(1.4..=1.9) * weight_kg,
            vi_l: rng.random_range(0.08..=0.15) * weight_kg,
            si_drift,
            si_phase: rng.random_range(0.0..std::f64::consts::TAU),
            si_step: None,
            counter_regulation_per_min: 0.0,
        }
    }

    /// `S_I` at time `t_min` (constant unless drift or a step is on).
    pub fn si_at(&self, t_min: f64) -> f64 {
        let step = match self.si_step {
            Some((from_min, factor)) if t_min >= from_min => factor,
            _ => 1.0,
        };
        step * self.si * (1.0 + self.si_drift * (std::f64::consts::TAU * t_min / 1440.0 + self.si_phase).sin())
    }
}

/// The model's state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IcuState {
    /// Glucose (mg/dL).
    pub g_mg_dl: f64,
    /// Insulin action (1/min).
    pub x_per_min: f64,
    /// Plasma insulin (mU/L).
    pub i1_mu_l: f64,
    /// Endogenous secretion drive (mU/L).
    pub i2_mu_l: f64,
}

/// Constant inputs over one piece.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Inputs {
    /// mU/min.
    u: f64,
    /// mg/min.
    f: f64,
}

fn derivative(p: &IcuParams, t_min: f64, s: &IcuState, i: Inputs) -> IcuState {
    let p3 = p.si_at(t_min) * p.p2_per_min;
    IcuState {
        g_mg_dl: -(p.p1_per_min + s.x_per_min) * s.g_mg_dl
            + p.p1_per_min * p.basal_glucose_mg_dl
            + i.f / p.vg_dl
            + p.counter_regulation_per_min * (REBOUND_BELOW_MG_DL - s.g_mg_dl).max(0.0),
        x_per_min: -p.p2_per_min * s.x_per_min + p3 * s.i1_mu_l,
        i1_mu_l: p.alpha * s.i2_mu_l.max(0.0) - p.n_per_min * s.i1_mu_l + i.u / p.vi_l,
        i2_mu_l: p.beta * p.gamma_s * (s.g_mg_dl - p.h_mg_dl) - p.n_per_min * s.i2_mu_l,
    }
}

fn axpy(s: &IcuState, k: &IcuState, h: f64) -> IcuState {
    IcuState {
        g_mg_dl: s.g_mg_dl + h * k.g_mg_dl,
        x_per_min: s.x_per_min + h * k.x_per_min,
        i1_mu_l: s.i1_mu_l + h * k.i1_mu_l,
        i2_mu_l: s.i2_mu_l + h * k.i2_mu_l,
    }
}

/// Integrates from `t0_min` for `dt_min` minutes with constant inputs, in RK4 steps of at most
/// `step_min`.
fn integrate(p: &IcuParams, mut s: IcuState, t0_min: f64, dt_min: f64, i: Inputs, step_min: f64) -> IcuState {
    let steps = (dt_min / step_min).ceil().max(1.0) as usize;
    let h = dt_min / steps as f64;
    for k in 0..steps {
        let t = t0_min + k as f64 * h;
        let k1 = derivative(p, t, &s, i);
        let k2 = derivative(p, t + h / 2.0, &axpy(&s, &k1, h / 2.0), i);
        let k3 = derivative(p, t + h / 2.0, &axpy(&s, &k2, h / 2.0), i);
        let k4 = derivative(p, t + h, &axpy(&s, &k3, h), i);
        s = IcuState {
            g_mg_dl: s.g_mg_dl + h / 6.0 * (k1.g_mg_dl + 2.0 * k2.g_mg_dl + 2.0 * k3.g_mg_dl + k4.g_mg_dl),
            x_per_min: s.x_per_min + h / 6.0 * (k1.x_per_min + 2.0 * k2.x_per_min + 2.0 * k3.x_per_min + k4.x_per_min),
            i1_mu_l: s.i1_mu_l + h / 6.0 * (k1.i1_mu_l + 2.0 * k2.i1_mu_l + 2.0 * k3.i1_mu_l + k4.i1_mu_l),
            i2_mu_l: s.i2_mu_l + h / 6.0 * (k1.i2_mu_l + 2.0 * k2.i2_mu_l + 2.0 * k3.i2_mu_l + k4.i2_mu_l),
        };
    }
    s
}

/// A virtual patient moving forward in time (hours at this boundary).
#[derive(Debug, Clone, PartialEq)]
pub struct VirtualPatient {
    /// Parameters.
    pub params: IcuParams,
    /// State now.
    pub state: IcuState,
    /// Now (h).
    pub t_h: f64,
    /// Integration step (min).
    pub step_min: f64,
}

impl VirtualPatient {
    /// A patient at time 0 with glucose `g0_mg_dl` and no insulin in the body.
    pub fn new(params: IcuParams, g0_mg_dl: f64) -> Self {
        VirtualPatient {
            params,
            state: IcuState { g_mg_dl: g0_mg_dl, x_per_min: 0.0, i1_mu_l: 0.0, i2_mu_l: 0.0 },
            t_h: 0.0,
            step_min: STEP_MIN,
        }
    }

    /// Moves to `to_h` with constant insulin (U/h) and feed (mL/h of `carbs_g_per_l`).
    pub fn advance(&mut self, to_h: f64, insulin_u_per_h: f64, feed_ml_per_h: f64, carbs_g_per_l: f64) {
        if to_h <= self.t_h {
            return;
        }
        let inputs = Inputs { u: insulin_u_per_h * 1000.0 / 60.0, f: feed_ml_per_h * carbs_g_per_l / 60.0 };
        self.state =
            integrate(&self.params, self.state, self.t_h * 60.0, (to_h - self.t_h) * 60.0, inputs, self.step_min);
        self.t_h = to_h;
    }

    /// Moves to `to_h` under piecewise-constant insulin (U/h) and feed (mL/h) schedules.
    pub fn advance_through(
        &mut self,
        to_h: f64,
        insulin_u_per_h: &crate::model::StepFunction,
        feed_ml_per_h: &crate::model::StepFunction,
        carbs_g_per_l: f64,
    ) {
        let mut cuts: Vec<f64> = insulin_u_per_h
            .change_times_between(self.t_h, to_h)
            .chain(feed_ml_per_h.change_times_between(self.t_h, to_h))
            .collect();
        cuts.sort_by(f64::total_cmp);
        for t in cuts.into_iter().chain(std::iter::once(to_h)) {
            let (i, f) = (insulin_u_per_h.value_at(self.t_h), feed_ml_per_h.value_at(self.t_h));
            self.advance(t, i, f, carbs_g_per_l);
        }
    }

    /// A dextrose bolus of `grams` D50 (g of glucose).
    pub fn give_dextrose(&mut self, grams: f64) {
        self.state.g_mg_dl += 1000.0 * grams / self.params.vg_dl;
    }

    /// Glucose now (mg/dL).
    pub fn glucose_mg_dl(&self) -> f64 {
        self.state.g_mg_dl
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::StepFunction;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn median(mut v: Vec<f64>) -> f64 {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    #[test]
    fn rk4_with_1_min_steps_stays_within_0_1_mg_dl_of_a_100_times_finer_step_over_48_h() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut worst: f64 = 0.0;
        for _ in 0..25 {
            let params = IcuParams::draw(&mut rng, 0.3);
            let insulin = StepFunction {
                initial: 2.0,
                changes: (1..16).map(|k| (3.0 * k as f64 + 0.37, rng.random_range(0.0..12.0))).collect(),
            };
            let feed = StepFunction {
                initial: 60.0,
                changes: (1..8)
                    .map(|k| (6.0 * k as f64 + 0.11, [0.0, 30.0, 60.0, 80.0][rng.random_range(0..4)]))
                    .collect(),
            };
            let mut coarse = VirtualPatient::new(params, 220.0);
            let mut fine = VirtualPatient { step_min: 0.01, ..coarse.clone() };
            for hour in 1..=48 {
                let t = f64::from(hour);
                coarse.advance_through(t, &insulin, &feed, 169.0);
                fine.advance_through(t, &insulin, &feed, 169.0);
                if hour == 20 {
                    coarse.give_dextrose(12.5);
                    fine.give_dextrose(12.5);
                }
                worst = worst.max((coarse.glucose_mg_dl() - fine.glucose_mg_dl()).abs());
            }
        }
        assert!(worst < 0.1, "worst glucose difference {worst} mg/dL");
    }

    #[test]
    fn the_cohort_ranges_give_the_documented_steady_states() {
        // 48 h of a constant 60 mL/h feed of 140 g/L: median BG near 227 mg/dL without insulin,
        // 178 at 2 U/h, 144 at 4 U/h and 105 at 8 U/h (spec/simulator-and-trial.md).
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let cohort: Vec<IcuParams> = (0..400).map(|_| IcuParams::draw(&mut rng, 0.0)).collect();
        for (rate, expected) in [(0.0, 227.0), (2.0, 178.0), (4.0, 144.0), (8.0, 105.0)] {
            let bgs: Vec<f64> = cohort
                .iter()
                .map(|p| {
                    let mut v = VirtualPatient::new(*p, 200.0);
                    v.advance(48.0, rate, 60.0, 140.0);
                    v.glucose_mg_dl()
                })
                .collect();
            let m = median(bgs);
            assert!((m - expected).abs() < 0.06 * expected, "{rate} U/h: median {m}, expected near {expected}");
        }
    }

    #[test]
    fn the_rebound_lifts_a_falling_patient_only_below_90() {
        // A sensitive patient on much insulin and no feed falls below 90; with the rebound the
        // fall stops higher. Kept above 90 (a feed and no insulin), the two are the same.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let p = IcuParams { si: 3e-4, ..IcuParams::draw(&mut rng, 0.0) };
        let with = IcuParams { counter_regulation_per_min: 0.02, ..p };
        let low = |q: IcuParams| {
            let mut v = VirtualPatient::new(q, 150.0);
            v.advance(12.0, 10.0, 0.0, 140.0);
            v.glucose_mg_dl()
        };
        let (plain, rebounding) = (low(p), low(with));
        assert!(plain < 80.0, "{plain}");
        assert!(rebounding > plain + 10.0, "{plain} {rebounding}");
        let high = |q: IcuParams| {
            let mut v = VirtualPatient::new(q, 200.0);
            v.advance(12.0, 0.0, 60.0, 140.0);
            v.glucose_mg_dl()
        };
        assert!(high(p) > REBOUND_BELOW_MG_DL);
        assert!((high(p) - high(with)).abs() < 1e-12);
    }

    #[test]
    fn dextrose_raises_glucose_by_its_dose_over_the_volume() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut v = VirtualPatient::new(IcuParams::draw(&mut rng, 0.0), 60.0);
        let vg = v.params.vg_dl;
        v.give_dextrose(25.0);
        assert!((v.glucose_mg_dl() - (60.0 + 25_000.0 / vg)).abs() < 1e-9);
    }
}
