//! The risk-bounded controller against the numbers of `spec/risk-aware.md`, Monte Carlo on
//! exact Ornstein-Uhlenbeck paths, and its properties.

use glycemic_cds::control::{
    ControlInputs, Envelope, LqrWeights, Outlook, RiskSettings, gauss_hermite, grid, normal_quantile, risk_bounded_lqg,
    risk_figures,
};
use glycemic_cds::model::{Params, StateEstimate, StepFunction};
use glycemic_cds::protocol::TargetRange;
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

fn worked_params() -> Params {
    Params { basal_glucose_mg_dl: 120.0, gamma_per_h: 0.5, sigma_mg_dl: 20.0, beta_mg_dl_per_u: 5.0 }
}

/// The spec's worked case with no sensitivity uncertainty (e = 0).
fn worked_outlook(d: f64) -> Outlook {
    let no_drift = RiskSettings { omega_per_sqrt_h: 0.0, ..RiskSettings::default() };
    Outlook::new(worked_params(), StateEstimate { mean_mg_dl: 140.0, var_mg2_dl2: 0.0 }, d, 0.0, false, &no_drift)
}

#[test]
fn the_worked_numbers_of_the_spec_hold() {
    for (d, no_margin, with_margin) in [(20.0, 6.6526, 5.9919), (60.0, 14.6526, 13.9919)] {
        let o = worked_outlook(d);
        let a = o.u_max(80.0, 0.05, 2.0);
        let b = o.u_max(80.0, 0.05, 2.5);
        println!("d = {d}: u_max = {a:.4} (no margin), {b:.4} (30-minute margin)");
        assert!((a - no_margin).abs() < 1e-3, "{a}");
        assert!((b - with_margin).abs() < 1e-3, "{b}");
    }
}

fn worked_inputs(d: f64) -> ControlInputs {
    ControlInputs {
        params: worked_params(),
        estimate: StateEstimate { mean_mg_dl: 140.0, var_mg2_dl2: 0.0 },
        nutrition_mg_dl_per_h: d,
        // A low mid-range (90) so that the LQG asks for more than the bounds allow.
        target: TargetRange { low: 80.0, high: 100.0 },
        hold_h: 2.0,
        latest_bg_mg_dl: 140.0,
        hypo_threshold_mg_dl: 100.0,
        dextrose_g: None,
        previous_rate_u_per_h: 20.0,
        se_ln_beta: 0.0,
        innovation_z: None,
        weight_kg: 80.0,
    }
}

#[test]
fn a_full_recommendation_on_the_worked_case_is_set_by_the_equilibrium_cap() {
    let risk = RiskSettings { omega_per_sqrt_h: 0.0, late_margin_h: 0.0, ..RiskSettings::default() };
    for (d, expected) in [(20.0, 6.0), (60.0, 14.0)] {
        let a = risk_bounded_lqg(&worked_inputs(d), LqrWeights::default(), &risk, &Envelope::default());
        let codes: Vec<(&str, Option<f64>, bool)> =
            a.guards.iter().map(|g| (g.code(), g.value_u_per_h(), g.binding())).collect();
        println!("d = {d}: rate {} (LQG {:.3}), guards {codes:?}", a.rate_u_per_h, a.raw_rate_u_per_h);
        assert!((a.rate_u_per_h - expected).abs() < 1e-9, "{}", a.rate_u_per_h);
        let binding: Vec<_> = a.guards.iter().filter(|g| g.binding()).map(|g| g.code()).collect();
        assert_eq!(binding, ["equilibrium_cap"]);
        assert!(a.guards.iter().any(|g| g.code() == "equilibrium_cap" && g.value_u_per_h() == Some(expected)));
        assert_eq!(a.controller, "risk-bounded");
    }
}

/// One exact OU transition of the MSG model over `h` hours at constant inputs.
fn exact_step(rng: &mut ChaCha8Rng, p: &Params, beta: f64, g: f64, d: f64, u: f64, h: f64) -> f64 {
    let a = (-p.gamma_per_h * h).exp();
    let eq = p.basal_glucose_mg_dl + (d - beta * u) / p.gamma_per_h;
    let z: f64 = StandardNormal.sample(rng);
    eq + a * (g - eq) + p.sigma_mg_dl * (1.0 - a * a).sqrt() * z
}

/// Share of exact paths (15-minute steps) below `limit` at `h` hours, under rate `u`, with
/// beta drawn per path as `beta exp(e xi)`.
fn monte_carlo_below(o: &Outlook, u: f64, h: f64, e: f64, limit: f64, n: usize, seed: u64) -> f64 {
    let (p, start, d) = (&o.params, o.start.mean_mg_dl, o.nutrition_mg_dl_per_h);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let steps = grid(h);
    let mut below = 0usize;
    for _ in 0..n {
        let xi: f64 = StandardNormal.sample(&mut rng);
        let beta = p.beta_mg_dl_per_u * (e * xi).exp();
        let (mut g, mut t) = (start, 0.0);
        for &next in &steps {
            g = exact_step(&mut rng, p, beta, g, d, u, next - t);
            t = next;
        }
        below += usize::from(g < limit);
    }
    below as f64 / n as f64
}

#[test]
fn monte_carlo_puts_the_chance_below_l_at_u_max_at_alpha_without_uncertainty_and_below_it_with() {
    let n = 100_000;
    // No uncertainty, no margin: the binding time is h (the mean falls monotonically here).
    let o = worked_outlook(20.0);
    let u = o.u_max(80.0, 0.05, 2.0);
    let p = monte_carlo_below(&o, u, 2.0, 0.0, 80.0, n, 11);
    println!("e = 0: u_max {u:.4}, P(BG(2 h) < 80) = {p:.4} over {n} exact paths");
    assert!((0.045..=0.055).contains(&p), "{p}");

    // With the default drift and a fit standard error of 0.2: beta drawn from its distribution.
    let risk = RiskSettings::default();
    let o =
        Outlook::new(worked_params(), StateEstimate { mean_mg_dl: 140.0, var_mg2_dl2: 0.0 }, 20.0, 0.2, false, &risk);
    let u = o.u_max(80.0, 0.05, 2.0);
    let p = monte_carlo_below(&o, u, 2.0, o.e(2.0), 80.0, n, 12);
    println!("e(2 h) = {:.3}: u_max {u:.4}, P(BG(2 h) < 80) = {p:.4}", o.e(2.0));
    assert!(u > 0.0 && p <= 0.05, "{p}");
}

#[test]
fn the_gauss_hermite_rule_integrates_the_normal_moments() {
    let rule = gauss_hermite();
    assert_eq!(rule.len(), 20);
    let moment = |f: &dyn Fn(f64) -> f64| rule.iter().map(|&(x, w)| w * f(x)).sum::<f64>();
    assert!((moment(&|_| 1.0) - 1.0).abs() < 1e-12);
    assert!(moment(&|x| x).abs() < 1e-12);
    assert!((moment(&|x| x * x) - 1.0).abs() < 1e-10);
    assert!((moment(&|x| x.powi(4)) - 3.0).abs() < 1e-9);
    assert!((moment(&|x| x.powi(10)) - 945.0).abs() < 1e-6);
    // E[exp(s xi)] = exp(s^2 / 2), the shape the risk figures integrate.
    assert!((moment(&|x| (0.7 * x).exp()) - (0.245f64).exp()).abs() < 1e-10);
}

#[test]
fn the_gauss_hermite_risk_figures_agree_with_monte_carlo_on_20_random_cases() {
    let mut rng = ChaCha8Rng::seed_from_u64(20);
    let n = 40_000;
    let mut worst = 0.0f64;
    for case in 0..20 {
        let p = Params {
            basal_glucose_mg_dl: rng.random_range(80.0..200.0),
            gamma_per_h: rng.random_range(0.1..1.5),
            sigma_mg_dl: rng.random_range(10.0..50.0),
            beta_mg_dl_per_u: rng.random_range(2.0..20.0),
        };
        let start =
            StateEstimate { mean_mg_dl: rng.random_range(90.0..260.0), var_mg2_dl2: rng.random_range(0.0..200.0) };
        let d = rng.random_range(0.0..80.0);
        let u = rng.random_range(0.0..8.0);
        let next_check = [0.5, 1.0, 2.0][case % 3];
        let se = rng.random_range(0.0..0.5);
        let risk = RiskSettings::default();
        let o = Outlook::new(p, start, d, se, false, &risk);
        let f = risk_figures(&o, &StepFunction::constant(u), next_check, risk.late_margin_h);
        // Monte Carlo: for each grid time, paths from a start drawn from the estimate, with a
        // beta of that time's uncertainty; the largest pointwise share, as the figures define.
        let pointwise = |t: f64, limit: f64, below: bool, seed: u64| -> f64 {
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            let e = o.e(t);
            let mut hits = 0usize;
            for _ in 0..n {
                let z0: f64 = StandardNormal.sample(&mut r);
                let xi: f64 = StandardNormal.sample(&mut r);
                let beta = p.beta_mg_dl_per_u * (e * xi).exp();
                let g = exact_step(&mut r, &p, beta, start.mean_mg_dl + start.var_mg2_dl2.sqrt() * z0, d, u, t);
                hits += usize::from(if below { g < limit } else { g > limit });
            }
            hits as f64 / n as f64
        };
        let times = grid(next_check + risk.late_margin_h);
        let seed = 1000 * case as u64;
        let mc70 = times.iter().map(|&t| pointwise(t, 70.0, true, seed + 1)).fold(0.0, f64::max);
        let mc80 = times.iter().map(|&t| pointwise(t, 80.0, true, seed + 1)).fold(0.0, f64::max);
        let mc250 = pointwise(next_check, 250.0, false, seed + 2);
        println!(
            "case {case}: p<70 {:.4}/{mc70:.4}  p<80 {:.4}/{mc80:.4}  p>250 {:.4}/{mc250:.4}",
            f.p_below_70, f.p_below_80, f.p_above_250
        );
        for (gh, mc) in [(f.p_below_70, mc70), (f.p_below_80, mc80), (f.p_above_250, mc250)] {
            worst = worst.max((gh - mc).abs());
        }
    }
    println!("largest difference: {worst:.4}");
    assert!(worst < 0.01, "{worst}");
}

fn arbitrary_inputs() -> impl Strategy<Value = ControlInputs> {
    (
        (60.0..250.0f64, 0.05..3.0f64, 5.0..80.0f64, 1.0..40.0f64),
        (70.0..400.0f64, 0.0..400.0f64, 0.0..150.0f64),
        (0.25..4.0f64, 0.0..25.0f64, 0.0..1.0f64, -4.0..4.0f64),
        prop::option::of(5.0..25.0f64),
    )
        .prop_map(|((basal, gamma, sigma, beta), (x_hat, p0, d), (hold, prev, se, z), dextrose)| ControlInputs {
            params: Params {
                basal_glucose_mg_dl: basal,
                gamma_per_h: gamma,
                sigma_mg_dl: sigma,
                beta_mg_dl_per_u: beta,
            },
            estimate: StateEstimate { mean_mg_dl: x_hat, var_mg2_dl2: p0 },
            nutrition_mg_dl_per_h: d,
            target: TargetRange { low: 80.0, high: 180.0 },
            hold_h: hold,
            latest_bg_mg_dl: x_hat,
            hypo_threshold_mg_dl: 100.0,
            dextrose_g: dextrose.filter(|_| x_hat < 100.0),
            previous_rate_u_per_h: prev,
            se_ln_beta: se,
            innovation_z: Some(z),
            weight_kg: 80.0,
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, rng_seed: proptest::test_runner::RngSeed::Fixed(9), ..ProptestConfig::default() })]

    #[test]
    fn u_max_falls_with_sigma_l_omega_and_p0_and_rises_with_alpha(
        i in arbitrary_inputs(), factor in 1.05..3.0f64, horizon in 0.25..4.5f64,
    ) {
        let risk = RiskSettings::default();
        let o = Outlook::new(i.params, i.estimate, i.nutrition_mg_dl_per_h, i.se_ln_beta, false, &risk);
        let cap = |o: &Outlook, l: f64, alpha: f64| o.u_max(l, alpha, horizon).max(0.0);
        let base = cap(&o, risk.low_mg_dl, risk.alpha);
        let tol = 1e-9 * (1.0 + base.abs());
        let more_sigma = Outlook { params: Params { sigma_mg_dl: i.params.sigma_mg_dl * factor, ..i.params }, ..o };
        prop_assert!(cap(&more_sigma, risk.low_mg_dl, risk.alpha) <= base + tol);
        prop_assert!(cap(&o, risk.low_mg_dl * factor.min(1.5), risk.alpha) <= base + tol);
        let more_drift = RiskSettings { omega_per_sqrt_h: risk.omega_per_sqrt_h * factor, ..risk };
        let o_drift = Outlook::new(i.params, i.estimate, i.nutrition_mg_dl_per_h, i.se_ln_beta, false, &more_drift);
        prop_assert!(cap(&o_drift, risk.low_mg_dl, risk.alpha) <= base + tol);
        let more_p0 = Outlook { start: StateEstimate { var_mg2_dl2: i.estimate.var_mg2_dl2 * factor + 1.0, ..i.estimate }, ..o };
        prop_assert!(cap(&more_p0, risk.low_mg_dl, risk.alpha) <= base + tol);
        prop_assert!(cap(&o, risk.low_mg_dl, (risk.alpha * factor).min(0.4)) >= base - tol);
    }

    #[test]
    fn the_advised_rate_rises_at_most_3_u_per_h_and_never_exceeds_u_eq_unless_0(i in arbitrary_inputs()) {
        let risk = RiskSettings::default();
        let a = risk_bounded_lqg(&i, LqrWeights::default(), &risk, &Envelope::default());
        prop_assert!(a.rate_u_per_h <= i.previous_rate_u_per_h + risk.step_limit_u_per_h + 1e-9,
            "{} after {}", a.rate_u_per_h, i.previous_rate_u_per_h);
        let surprise = i.innovation_z.is_some_and(|z| z < -risk.surprise_sd);
        let mut start = i.estimate;
        if let Some(g) = i.dextrose_g {
            start.mean_mg_dl += glycemic_cds::units::dextrose_rise_mg_dl(g, i.weight_kg);
        }
        let o = Outlook::new(i.params, start, i.nutrition_mg_dl_per_h, i.se_ln_beta, surprise, &risk);
        let u_eq = o.u_eq(risk.equilibrium_floor_mg_dl, i.hold_h);
        prop_assert!(a.rate_u_per_h == 0.0 || a.rate_u_per_h <= u_eq + 1e-9, "{} > u_eq {}", a.rate_u_per_h, u_eq);
        prop_assert!((0.0..=25.0).contains(&a.rate_u_per_h));
        let tenths = a.rate_u_per_h * 10.0;
        prop_assert!((tenths - tenths.round()).abs() < 1e-6);
        prop_assert!(a.next_check_after_h <= i.hold_h + 1e-9 && a.next_check_after_h >= 0.25 - 1e-9);
        if surprise { prop_assert!(a.next_check_after_h <= 1.0 + 1e-9); }
        if i.latest_bg_mg_dl < 100.0 { prop_assert!(a.rate_u_per_h == 0.0); }
    }
}

#[test]
fn no_insulin_that_still_risks_a_low_gives_zero_and_a_15_minute_check() {
    let mut i = worked_inputs(0.0);
    i.estimate.mean_mg_dl = 105.0;
    i.latest_bg_mg_dl = 105.0;
    i.params.basal_glucose_mg_dl = 60.0;
    let a = risk_bounded_lqg(&i, LqrWeights::default(), &RiskSettings::default(), &Envelope::default());
    assert!(a.rate_u_per_h.abs() < 1e-12);
    assert!((a.next_check_after_h - 0.25).abs() < 1e-12);
    assert!(a.guards.iter().any(|g| g.code() == "risk_at_zero_insulin" && g.binding()));
    assert!(normal_quantile(0.95) > 1.64 && normal_quantile(0.95) < 1.65);
}

/// A 24 h dataset from the MSG model itself: BG hourly, insulin changed every 3 h, nutrition
/// every 8 h, exact transitions between events.
fn simulated_day(rng: &mut ChaCha8Rng, p: &Params) -> glycemic_cds::model::PatientData {
    use glycemic_cds::model::{Observation, PatientData};
    let insulin = StepFunction {
        initial: rng.random_range(1.0..4.0),
        changes: (1..8).map(|k| (3.0 * k as f64, rng.random_range(0.0..6.0))).collect(),
    };
    let nutrition = StepFunction {
        initial: rng.random_range(20.0..60.0),
        changes: vec![(8.0, rng.random_range(0.0..80.0)), (16.0, rng.random_range(0.0..80.0))],
    };
    let mut g = p.equilibrium_mg_dl(nutrition.initial, insulin.initial);
    let mut glucose = vec![Observation { t_h: 0.0, glucose_mg_dl: g }];
    for k in 1..=24 {
        // Hourly steps; insulin and nutrition change on whole hours only.
        let t0 = (k - 1) as f64;
        g = exact_step(rng, p, p.beta_mg_dl_per_u, g, nutrition.value_at(t0), insulin.value_at(t0), 1.0);
        glucose.push(Observation { t_h: k as f64, glucose_mg_dl: g });
    }
    PatientData { glucose, insulin_u_per_h: insulin, nutrition_mg_dl_per_h: nutrition }
}

#[test]
fn the_standard_error_of_ln_beta_matches_its_spread_over_simulated_days() {
    use glycemic_cds::model::{EventGrid, fit, ln_beta_standard_error};
    let sets = [
        Params { basal_glucose_mg_dl: 120.0, gamma_per_h: 0.5, sigma_mg_dl: 20.0, beta_mg_dl_per_u: 5.0 },
        Params { basal_glucose_mg_dl: 150.0, gamma_per_h: 0.3, sigma_mg_dl: 25.0, beta_mg_dl_per_u: 8.0 },
        Params { basal_glucose_mg_dl: 100.0, gamma_per_h: 0.8, sigma_mg_dl: 15.0, beta_mg_dl_per_u: 12.0 },
        Params { basal_glucose_mg_dl: 180.0, gamma_per_h: 0.4, sigma_mg_dl: 30.0, beta_mg_dl_per_u: 10.0 },
        Params { basal_glucose_mg_dl: 130.0, gamma_per_h: 1.0, sigma_mg_dl: 20.0, beta_mg_dl_per_u: 20.0 },
    ];
    let (mut ratios, mut sd_ratios) = (Vec::new(), Vec::new());
    for (k, p) in sets.iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(500 + k as u64);
        let (mut ln_betas, mut ses) = (Vec::new(), Vec::new());
        for _ in 0..250 {
            let data = simulated_day(&mut rng, p);
            let grid = EventGrid::new(&data);
            let f = fit(&grid, &Default::default()).unwrap();
            let beta_at_bound = f
                .warnings
                .iter()
                .any(|w| matches!(w, glycemic_cds::model::FitWarning::AtBound { parameter: "beta_mg_dl_per_u", .. }));
            if !f.converged || beta_at_bound {
                continue;
            }
            ln_betas.push(f.params.beta_mg_dl_per_u.ln());
            ses.push(ln_beta_standard_error(&grid, &f.params));
        }
        let n = ln_betas.len() as f64;
        let mean = ln_betas.iter().sum::<f64>() / n;
        let spread = (ln_betas.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        ses.sort_by(f64::total_cmp);
        let median_se = ses[ses.len() / 2];
        let mut sorted = ln_betas.clone();
        sorted.sort_by(f64::total_cmp);
        let iqr = (sorted[3 * sorted.len() / 4] - sorted[sorted.len() / 4]) / 1.349;
        println!(
            "set {k}: {} fits; median se {median_se:.4}; spread of ln beta-hat: IQR/1.349 {iqr:.4} (ratio {:.3}), sd {spread:.4} (ratio {:.3})",
            ln_betas.len(),
            median_se / iqr,
            median_se / spread
        );
        assert!(ln_betas.len() >= 200);
        ratios.push(median_se / iqr);
        sd_ratios.push(median_se / spread);
    }
    ratios.sort_by(f64::total_cmp);
    sd_ratios.sort_by(f64::total_cmp);
    // ln beta-hat has heavy tails (days that barely show insulin's effect): the SD is driven by
    // a few outliers, so agreement is judged on the robust spread; the SD ratio is printed and
    // reported beside it (the README's "Standard error of ln beta").
    println!("median over the 5 sets: se / robust spread {:.3}, se / sd {:.3}", ratios[2], sd_ratios[2]);
    assert!((0.75..=1.25).contains(&ratios[2]), "{ratios:?}");
}

#[test]
fn the_standard_error_agrees_with_a_hessian_of_the_direct_likelihood() {
    use glycemic_cds::model::{EventGrid, fit, ln_beta_standard_error, neg_log_likelihood};
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let p = worked_params();
    for _ in 0..12 {
        let data = simulated_day(&mut rng, &p);
        let grid = EventGrid::new(&data);
        let f = fit(&grid, &Default::default()).unwrap();
        // Independent: central differences of the segment-by-segment likelihood, step 1e-3.
        let x0 = [
            f.params.basal_glucose_mg_dl.ln(),
            f.params.gamma_per_h.ln(),
            f.params.sigma_mg_dl.ln(),
            f.params.beta_mg_dl_per_u.ln(),
        ];
        let nll = |x: [f64; 4]| {
            neg_log_likelihood(
                &grid,
                &Params {
                    basal_glucose_mg_dl: x[0].exp(),
                    gamma_per_h: x[1].exp(),
                    sigma_mg_dl: x[2].exp(),
                    beta_mg_dl_per_u: x[3].exp(),
                },
            )
        };
        let h = 1e-3;
        let mut m = nalgebra::Matrix4::<f64>::zeros();
        for i in 0..4 {
            for j in 0..4 {
                let at = |si: f64, sj: f64| {
                    let mut x = x0;
                    x[i] += si * h;
                    x[j] += sj * h;
                    nll(x)
                };
                m[(i, j)] = (at(1.0, 1.0) - at(1.0, -1.0) - at(-1.0, 1.0) + at(-1.0, -1.0)) / (4.0 * h * h);
            }
        }
        let dense = m.try_inverse().unwrap()[(3, 3)].sqrt();
        let ours = ln_beta_standard_error(&grid, &f.params);
        println!("se of ln beta: {ours:.5} (profile sums) vs {dense:.5} (direct likelihood)");
        if dense >= 1.0 {
            assert!((ours - 1.0).abs() < 1e-12, "clamped to 1: {ours}");
        } else {
            assert!((ours - dense).abs() < 0.02 * dense, "{ours} vs {dense}");
        }
    }
}
