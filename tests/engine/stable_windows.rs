//! Stable windows (`risk-aware.md` R13 and issue 30): a patient held in range for 24 h on a
//! steady drip and feed. The model should see nothing to change: with the whole fit's spread,
//! the chance of BG < 70 at the next check at most 1% for the rate in force and for the
//! advised one, the advised rate within 30% of the rate in force, and the next check no sooner
//! than the chart's. Each window under charts A and B; the beta-only figures of Revision 2 are
//! printed beside (`cargo test --test engine stable_windows -- --nocapture`).
//!
//! Asserted with the example ward's prior (`examples/prior-ward.json`) and the default spread,
//! the nested posterior. `GCDS_STABLE_PRIOR` measures others: `population` the shipped
//! population prior (the service's default since R9), `none` the paper's MLE, a `.json` path a
//! prior file used as the shipped one is (the fit only); `GCDS_STABLE_SPREAD=importance` the
//! whole fit by importance sampling over the normal posterior. Measured (`cargo test --release
//! --test engine stable_windows -- --nocapture`):
//!
//! - without a prior these fits sit at their bounds (basal glucose 400, or gamma 5 and beta
//!   200), the observed information there says next to nothing about the parameters, and the
//!   importance sampling's figure at the rate in force is 7-17% (the beta-only one 1-24%); two
//!   of the windows have no model advice at all;
//! - under a population prior the fits are plausible (basal glucose 124-159, beta 8-22); the
//!   normal posterior's figure grows with the prior's width (at most 0.15% with the learned
//!   covariance, 1.1% widened 2x, 4.0% widened 4x, the shipped prior), because it follows the
//!   ridge's tangent; the nested posterior, which keeps the ridge straight, gives at most 0.01%
//!   under the example ward's prior and the shipped one.

use glycemic_cds::advice::{AdviceSettings, advise_with_order};
use glycemic_cds::control::{Controller, LqrWeights, RiskSettings, SpreadMethod};
use glycemic_cds::protocol::Charts;
use glycemic_cds::window::{Window, WindowRequest};
use rand::{Rng, SeedableRng};
use serde_json::json;
use time::{Duration, OffsetDateTime, macros::datetime};

const DECISION: OffsetDateTime = datetime!(2026-03-02 14:00 UTC);

fn at(min_before: f64) -> String {
    glycemic_cds::units::rfc3339(DECISION - Duration::seconds_f64(min_before * 60.0))
}

/// 24 h on `rate` U/h and a feed of `feed_ml_per_h`, hourly readings within `level` +- 8
/// mg/dL (seeded), the last one 10 minutes before the decision.
fn stable(protocol: &str, rate: f64, level: f64, feed_ml_per_h: f64, seed: u64) -> Window {
    window_of(stable_request(protocol, rate, level, feed_ml_per_h, seed))
}

fn window_of(request: serde_json::Value) -> Window {
    let request: WindowRequest = serde_json::from_value(request).unwrap();
    Window::from_request(request, &Charts::shipped()).unwrap()
}

/// The request of [`stable`], to be changed before it is read.
fn stable_request(protocol: &str, rate: f64, level: f64, feed_ml_per_h: f64, seed: u64) -> serde_json::Value {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let glucose: Vec<_> = (0..=24)
        .map(|k| {
            let min = 10.0 + 60.0 * (24 - k) as f64;
            json!({ "time": at(min), "value": (level + rng.random_range(-8.0..8.0_f64)).round(), "unit": "mg/dL" })
        })
        .collect();
    let w = json!({
        "patient_id": "stable",
        "decision_time": glycemic_cds::units::rfc3339(DECISION),
        "protocol": protocol,
        "weight_kg": 80,
        "glucose": glucose,
        "insulin": [{ "time": at(25.0 * 60.0), "rate_u_per_h": rate }],
        "nutrition": [{ "time": at(25.0 * 60.0), "rate_ml_per_h": feed_ml_per_h, "carbs_g_per_l": 140 }],
    });
    w
}

/// The risk-bounded controller with `spread`, and the example ward's prior unless
/// `GCDS_STABLE_PRIOR` names another (see the module docs).
fn settings(spread: SpreadMethod) -> AdviceSettings {
    // `GCDS_STABLE_SPREAD=importance` measures the whole fit's importance sampling over the
    // normal posterior in the nested posterior's place.
    let spread = match (spread, std::env::var("GCDS_STABLE_SPREAD").as_deref()) {
        (SpreadMethod::WholeFitNested, Ok("importance")) => SpreadMethod::WholeFit,
        (s, _) => s,
    };
    // `GCDS_STABLE_HOLD_IN_RANGE=1` measures the in-range hold (`hold_in_range`).
    let hold_in_range = std::env::var("GCDS_STABLE_HOLD_IN_RANGE").is_ok();
    let risk = RiskSettings { spread, hold_in_range, ..RiskSettings::default() };
    let s = AdviceSettings {
        controller: Controller::RiskBounded { weights: LqrWeights::default(), risk },
        ..Default::default()
    };
    match std::env::var("GCDS_STABLE_PRIOR").as_deref() {
        Ok("none") => s,
        Ok("population") => glycemic_cds::advice::PriorInUse::population().apply(s),
        // A prior file used as the shipped one is (the fit only), to compare widenings.
        Ok(path) if path.ends_with(".json") => {
            let (file, prior) = glycemic_cds::model::PriorFile::parse(&std::fs::read(path).unwrap()).unwrap();
            glycemic_cds::advice::PriorInUse { prior, provenance: file.provenance, ward: false }.apply(s)
        }
        _ => {
            let bytes = std::fs::read(format!("{}/examples/prior-ward.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
            s.with_prior(glycemic_cds::model::PriorFile::parse(&bytes).unwrap().1)
        }
    }
}

/// One stable window's outcome under the whole fit's spread (the nested posterior).
struct Row {
    label: String,
    rate_in_force: f64,
    /// The advised rate and next check (h), or why there is no model advice.
    advised: Result<(f64, f64), String>,
    chart_check_h: f64,
    p70_in_force: f64,
    p70_advised: f64,
}

/// Every stable window under both charts; prints each with the beta-only figures beside.
fn rows() -> Vec<Row> {
    let charts = Charts::shipped();
    let mut out = Vec::new();
    // (rate, feed, seed), at the middle of each chart's target and 5 mg/dL either side of it
    // (A 120-150, B 140-180).
    let cases = [(3.0, 50.0, 1), (1.5, 40.0, 2), (6.0, 60.0, 3), (2.0, 30.0, 4)];
    for (k, (rate, feed, seed)) in cases.into_iter().enumerate() {
        for (chart_id, middle) in [("A", 135.0), ("B", 160.0)] {
            let level = middle + [0.0, -5.0, 5.0, 0.0][k];
            let window = stable(chart_id, rate, level, feed, seed);
            let chart = charts.get(chart_id).unwrap();
            let whole = advise_with_order(&window, chart, &settings(SpreadMethod::WholeFitNested), Some(rate)).unwrap();
            let beta = advise_with_order(&window, chart, &settings(SpreadMethod::BetaOnly), Some(rate)).unwrap();
            let label = format!("{rate} U/h at {level} mg/dL, feed {feed} ml/h, chart {chart_id}");
            let chart_check_h = whole.decision.chart.next_check_after_h;
            let (Ok(advice), Some(risk)) = (&whole.decision.controller, whole.decision.risk) else {
                println!("{label}: no model advice ({:?})", whole.decision.controller);
                out.push(Row {
                    label,
                    rate_in_force: rate,
                    advised: Err(format!("{:?}", whole.decision.controller)),
                    chart_check_h,
                    p70_in_force: f64::NAN,
                    p70_advised: f64::NAN,
                });
                continue;
            };
            // The record keeps the beta-only figures beside the whole fit's.
            let wire = glycemic_cds::wire::Recommendation::new(
                &window,
                chart,
                &whole,
                &settings(SpreadMethod::WholeFitNested),
                &Default::default(),
            );
            let json = serde_json::to_value(&wire).unwrap();
            assert!(json["lqg"]["risk"]["lqg_beta_only"]["p_below_70_at_next_check"].is_number(), "{label}");
            assert!(beta.decision.risk.is_some_and(|r| r.controller_beta_only.is_none()), "{label}");
            let (p70_in_force, p70_advised) =
                (risk.order.unwrap().p_below_70_at_check, risk.controller.p_below_70_at_check);
            let beta_controller = beta.decision.controller.as_ref().ok();
            let beta_risk = beta.decision.risk;
            let fit = whole.decision.fit.as_ref().unwrap().params;
            println!(
                "{label}: advised {:.1} U/h (beta-only {:.1}), check {:.2} h (chart {chart_check_h:.2} h, beta-only {:.2}); P(BG < 70 at the check) at the rate in force {p70_in_force:.4} (beta-only {:.4}), advised {p70_advised:.4} (beta-only {:.4}); fit G_b {:.0} beta {:.1} gamma {:.2}",
                advice.rate_u_per_h,
                beta_controller.map_or(f64::NAN, |a| a.rate_u_per_h),
                advice.next_check_after_h,
                beta_controller.map_or(f64::NAN, |a| a.next_check_after_h),
                beta_risk.and_then(|r| r.order).map_or(f64::NAN, |r| r.p_below_70_at_check),
                beta_risk.map_or(f64::NAN, |r| r.controller.p_below_70_at_check),
                fit.basal_glucose_mg_dl,
                fit.beta_mg_dl_per_u,
                fit.gamma_per_h,
            );
            out.push(Row {
                label,
                rate_in_force: rate,
                advised: Ok((advice.rate_u_per_h, advice.next_check_after_h)),
                chart_check_h,
                p70_in_force,
                p70_advised,
            });
        }
    }
    out
}

#[test]
fn a_patient_held_in_range_on_a_steady_drip_has_no_low_figure_above_1_percent_and_no_early_check() {
    let mut failures = Vec::new();
    for r in rows() {
        let Ok((_, check_h)) = r.advised else {
            failures.push(format!("{}: {}", r.label, r.advised.unwrap_err()));
            continue;
        };
        if r.p70_in_force > 0.01 || r.p70_advised > 0.01 {
            failures.push(format!(
                "{}: P(BG < 70 at the check) {:.4} in force, {:.4} advised",
                r.label, r.p70_in_force, r.p70_advised
            ));
        }
        if check_h + 1e-9 < r.chart_check_h {
            failures.push(format!("{}: check after {check_h} h, the chart's {} h", r.label, r.chart_check_h));
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}

/// Issue 30's "advised rate within 30% of the rate in force". The controller aims at the
/// middle of the chart's target, so without the steady hold a patient held 5 mg/dL below it on
/// a low rate is advised a cut of more than 30% (1.5 -> 0.9 U/h at 155 mg/dL under chart B,
/// with either spread); with it (`hold_when_steady`, the default) every one of these windows
/// keeps its rate.
#[test]
fn a_patient_held_in_range_on_a_steady_drip_is_advised_within_30_percent_of_the_rate_in_force() {
    let failures: Vec<String> = rows()
        .into_iter()
        .filter_map(|r| match r.advised {
            Ok((rate, _)) if (rate - r.rate_in_force).abs() <= 0.3 * r.rate_in_force + 1e-9 => None,
            Ok((rate, _)) => Some(format!("{}: advised {rate} U/h against {}", r.label, r.rate_in_force)),
            Err(e) => Some(format!("{}: {e}", r.label)),
        })
        .collect();
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The steady hold (`hold_when_steady`) on the window it was made for (1.5 U/h at 155 mg/dL,
/// chart B, whose middle is 160): kept, and said; and each of its conditions taken away in turn
/// gives the controller's own rate back, without the message.
#[test]
fn a_steady_patient_keeps_the_rate_in_force_and_each_condition_is_needed() {
    let charts = Charts::shipped();
    let chart = charts.get("B").unwrap();
    let advise = |request: serde_json::Value, settings: &AdviceSettings| {
        let a = advise_with_order(&window_of(request), chart, settings, Some(1.5)).unwrap();
        let rate = a.decision.controller.as_ref().map(|c| c.rate_u_per_h).unwrap();
        (rate, a.warnings.iter().any(|w| w.code == "rate_held_steady"))
    };
    let base = || stable_request("B", 1.5, 155.0, 40.0, 2);
    let on = settings(SpreadMethod::WholeFitNested);
    let (rate, said) = advise(base(), &on);
    assert!((rate - 1.5).abs() < 1e-9 && said, "held: {rate} U/h, said {said}");
    // Without the rule the controller's own rate is a cut of more than 30%.
    let off = {
        let mut s = on;
        if let Controller::RiskBounded { risk, .. } = &mut s.controller {
            risk.hold_when_steady = false;
        }
        s
    };
    let (own, said) = advise(base(), &off);
    assert!(own < 1.05 && !said, "without the rule: {own} U/h, said {said}");
    // A rate change 3 h ago: not steady.
    let mut changed = base();
    changed["insulin"] = json!([
        { "time": at(25.0 * 60.0), "rate_u_per_h": 1.2 },
        { "time": at(3.0 * 60.0), "rate_u_per_h": 1.5 },
    ]);
    // A reading above the target (B: 140-180) 3 h ago.
    let mut high = base();
    high["glucose"][21]["value"] = json!(186);
    // A feed change 4 h ago.
    let mut fed = base();
    fed["nutrition"] = json!([
        { "time": at(25.0 * 60.0), "rate_ml_per_h": 30, "carbs_g_per_l": 140 },
        { "time": at(4.0 * 60.0), "rate_ml_per_h": 40, "carbs_g_per_l": 140 },
    ]);
    // An IV insulin bolus 2 h ago.
    let mut bolus = base();
    bolus["insulin_boluses"] = json!([{ "time": at(120.0), "units": 2 }]);
    // A fall from 178 to 142 inside the target over the last 6 h (6 mg/dL/h, under the falling
    // rule's limit): every reading in range, yet a trend.
    let mut falling = base();
    for k in 18..=24 {
        falling["glucose"][k]["value"] = json!(178 - 6 * (k - 18));
    }
    // Readings every 3 h: two in the last 6 h.
    let mut sparse = base();
    let kept: Vec<serde_json::Value> = sparse["glucose"]
        .as_array()
        .unwrap()
        .iter()
        .enumerate()
        .filter(|(k, _)| (24 - k) % 3 == 0)
        .map(|(_, v)| v.clone())
        .collect();
    sparse["glucose"] = json!(kept);
    // A rate charted again unchanged 2 h ago is no change: still held.
    let mut recharted = base();
    recharted["insulin"] = json!([
        { "time": at(25.0 * 60.0), "rate_u_per_h": 1.5 },
        { "time": at(2.0 * 60.0), "rate_u_per_h": 1.5 },
    ]);
    let (rate, said) = advise(recharted, &on);
    assert!((rate - 1.5).abs() < 1e-9 && said, "charted again unchanged: {rate} U/h, said {said}");
    for (name, request) in [
        ("a rate change 3 h ago", changed),
        ("a reading of 186 3 h ago", high),
        ("a feed change 4 h ago", fed),
        ("a bolus 2 h ago", bolus),
        ("a fall from 178 to 142", falling),
        ("two readings in 6 h", sparse),
    ] {
        // Without its conditions the rule does not hold (the controller's own rate may still
        // be the rate in force, as after the feed's rise).
        let (rate, said) = advise(request.clone(), &on);
        let (own, _) = advise(request, &off);
        assert!(!said && (rate - own).abs() < 1e-9, "{name}: {rate} U/h against {own} without the rule, said {said}");
    }
}

/// Measurement (not a check): the whole fit's chance at the rate in force, under the Gaussian
/// posterior in the log-parameters and under the exact posterior (the likelihood times the
/// prior), both by importance sampling from one wide proposal. Run with `-- --ignored
/// --nocapture` and `GCDS_STABLE_PRIOR`.
#[test]
#[ignore]
fn the_gaussian_posterior_against_the_exact_one_in_stable_windows() {
    use glycemic_cds::control::joint::mean_and_sd;
    use nalgebra::{Matrix4, Vector4};
    let charts = Charts::shipped();
    let s = settings(SpreadMethod::WholeFit);
    let prior = s.fit.prior;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    let cases = [(3.0, 50.0, 1), (1.5, 40.0, 2), (6.0, 60.0, 3), (2.0, 30.0, 4)];
    for (k, (rate, feed, seed)) in cases.into_iter().enumerate() {
        for (chart_id, middle) in [("A", 135.0), ("B", 160.0)] {
            let level = middle + [0.0, -5.0, 5.0, 0.0][k];
            let window = stable(chart_id, rate, level, feed, seed);
            let d = advise_with_order(&window, charts.get(chart_id).unwrap(), &s, Some(rate)).unwrap().decision;
            let (Some(fit), Some(cov), Some(start)) = (&d.fit, d.whole_fit.map(|w| w.covariance), d.estimate) else {
                continue;
            };
            let grid = glycemic_cds::model::EventGrid::new(&window.data);
            let p = fit.params;
            let x0 = crate::msg_sim::log_params(&p);
            let widen = 1.5;
            let c: Matrix4<f64> = (cov * (widen * widen)).cholesky().unwrap().l();
            let precision = cov.try_inverse().unwrap();
            let nutrition = window.data.nutrition_mg_dl_per_h.value_at(0.0);
            let t = d.chart.next_check_after_h;
            let exact_nll = |x: &Vector4<f64>| {
                let q = crate::msg_sim::params_of_logs(x);
                glycemic_cds::model::neg_log_likelihood(&grid, &q)
                    + prior.map_or(0.0, |pr| pr.neg_log_density(&[x[0], x[1], x[2], x[3]]))
            };
            let base = exact_nll(&x0);
            // The exact negative log posterior's Hessian at the fit, by central differences.
            let h = 1e-3;
            let hess = Matrix4::from_fn(|i, j| {
                let e = |k: usize| Vector4::from_fn(|r, _| if r == k { h } else { 0.0 });
                (exact_nll(&(x0 + e(i) + e(j))) - exact_nll(&(x0 + e(i) - e(j))) - exact_nll(&(x0 - e(i) + e(j)))
                    + exact_nll(&(x0 - e(i) - e(j))))
                    / (4.0 * h * h)
            });
            let grad = Vector4::from_fn(|i, _| {
                let e = Vector4::from_fn(|r, _| if r == i { h } else { 0.0 });
                (exact_nll(&(x0 + e)) - exact_nll(&(x0 - e))) / (2.0 * h)
            });
            println!(
                "  sd from the covariance {:?}, from the exact Hessian {:?}; gradient {:?}; eigenvalues of the precision {:?}, of the exact Hessian {:?}",
                (0..4).map(|i| format!("{:.3}", cov[(i, i)].sqrt())).collect::<Vec<_>>(),
                hess.try_inverse().map(|v| (0..4).map(|i| format!("{:.3}", v[(i, i)].sqrt())).collect::<Vec<_>>()),
                grad.iter().map(|g| format!("{g:.3}")).collect::<Vec<_>>(),
                precision.symmetric_eigen().eigenvalues.iter().map(|l| format!("{l:.3e}")).collect::<Vec<_>>(),
                hess.symmetric_eigen().eigenvalues.iter().map(|l| format!("{l:.3e}")).collect::<Vec<_>>(),
            );
            let (mut sg, mut wg, mut se, mut we, mut we2) = (0.0, 0.0, 0.0, 0.0, 0.0);
            let n = 200_000;
            for _ in 0..n {
                let z = Vector4::from_fn(|_, _| {
                    let (u1, u2): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random_range(0.0..1.0));
                    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
                });
                let x = x0 + c * z;
                let log_q = -0.5 * z.norm_squared();
                let dx = x - x0;
                let log_gauss = -0.5 * (dx.transpose() * precision * dx)[(0, 0)];
                let log_exact = -(exact_nll(&x) - base);
                let q = crate::msg_sim::params_of_logs(&x);
                let (m, sd) = mean_and_sd(&q, &start, nutrition, t, rate);
                let phi = glycemic_cds::control::normal_cdf((70.0 - m) / sd.max(1e-9));
                let (a, b) = ((log_gauss - log_q).exp(), (log_exact - log_q).exp());
                sg += a * phi;
                wg += a;
                if b.is_finite() {
                    se += b * phi;
                    we += b;
                    we2 += b * b;
                }
            }
            println!(
                "{rate} U/h at {level}, chart {chart_id}, t {t} h: P(<70) Gaussian {:.5}, exact {:.5} (ESS {:.0} of {n})",
                sg / wg,
                se / we,
                we * we / we2
            );
        }
    }
}

/// `hold_in_range`: in the stable windows off the middle of the target (where the LQG cuts a low
/// rate by more than 30%), the rate in force is kept with it and not without it; and a window
/// held above the target is not held (the rule is for BG inside the range only).
#[test]
fn with_hold_in_range_a_patient_held_in_range_keeps_the_rate_and_one_above_it_does_not() {
    let charts = Charts::shipped();
    let with = |hold: bool| {
        // The steady hold off, so that the wider rule is what is measured.
        let risk = RiskSettings { hold_in_range: hold, hold_when_steady: false, ..RiskSettings::default() };
        let s = AdviceSettings {
            controller: Controller::RiskBounded { weights: LqrWeights::default(), risk },
            ..Default::default()
        };
        let bytes = std::fs::read(format!("{}/examples/prior-ward.json", env!("CARGO_MANIFEST_DIR"))).unwrap();
        s.with_prior(glycemic_cds::model::PriorFile::parse(&bytes).unwrap().1)
    };
    let rate_of = |chart_id: &str, level: f64, hold: bool| {
        let window = stable(chart_id, 1.5, level, 40.0, 2);
        let a = advise_with_order(&window, charts.get(chart_id).unwrap(), &with(hold), Some(1.5)).unwrap();
        a.decision.controller.as_ref().map(|c| c.rate_u_per_h).unwrap()
    };
    // 155 mg/dL under chart B (140-180): cut by more than 30% without the rule, kept with it.
    let (without, held) = (rate_of("B", 155.0, false), rate_of("B", 155.0, true));
    assert!(without < 1.05, "without the rule the LQG cuts 1.5 U/h to {without}");
    assert!((held - 1.5).abs() < 1e-9, "held in range: {held}");
    // 200 mg/dL under chart B is above the target: the rule does not apply.
    let (above_without, above_held) = (rate_of("B", 200.0, false), rate_of("B", 200.0, true));
    assert!(
        (above_held - above_without).abs() < 1e-9,
        "above the target the rule changes nothing: {above_held} against {above_without}"
    );
}
