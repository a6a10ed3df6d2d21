//! The risk-bounded controller against the numbers of `spec/risk-aware.md`, Monte Carlo on
//! exact Ornstein-Uhlenbeck paths, and its properties.

use glycemic_cds::control::{
    ControlInputs, Envelope, LqrWeights, Outlook, RATE_TOLERANCE_U_PER_H, RiskSettings, gauss_hermite, grid,
    normal_cdf, normal_quantile, risk_bounded_lqg, risk_figures,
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
    Outlook::new(worked_params(), StateEstimate { mean_mg_dl: 140.0, var_mg2_dl2: 0.0 }, d, 0.0, None, false, &no_drift)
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
        whole_fit: None,
        innovation_z: None,
        weight_kg: 80.0,
        history: Default::default(),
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
        assert_eq!(a.controller().name(), "risk-bounded");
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
/// beta drawn per path as `beta exp(e xi)` and the start from the outlook's estimate.
fn monte_carlo_below(o: &Outlook, u: f64, h: f64, e: f64, limit: f64, n: usize, seed: u64) -> f64 {
    let (p, d) = (&o.params, o.nutrition_mg_dl_per_h);
    let start_sd = o.start.var_mg2_dl2.sqrt();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let steps = grid(h);
    let mut below = 0usize;
    for _ in 0..n {
        // The start is drawn only when it is uncertain (the worked cases' draws stay as they were).
        let x0: f64 = if start_sd > 0.0 { StandardNormal.sample(&mut rng) } else { 0.0 };
        let xi: f64 = StandardNormal.sample(&mut rng);
        let beta = p.beta_mg_dl_per_u * (e * xi).exp();
        let (mut g, mut t) = (o.start.mean_mg_dl + start_sd * x0, 0.0);
        for &next in &steps {
            g = exact_step(&mut rng, p, beta, g, d, u, next - t);
            t = next;
        }
        below += usize::from(g < limit);
    }
    below as f64 / n as f64
}

/// [`monte_carlo_below`] at time `t` with the outlook's own uncertainty of beta, `e(t)`.
fn monte_carlo_below_from(o: &Outlook, u: f64, t: f64, limit: f64, n: usize, seed: u64) -> f64 {
    monte_carlo_below(o, u, t, o.e(t), limit, n, seed)
}

#[test]
fn monte_carlo_puts_the_chance_below_l_at_u_max_at_alpha_with_and_without_uncertainty() {
    let n = 100_000;
    // No uncertainty, no margin: the binding time is h (the mean falls monotonically here).
    let o = worked_outlook(20.0);
    let u = o.u_max(80.0, 0.05, 2.0);
    let p = monte_carlo_below(&o, u, 2.0, 0.0, 80.0, n, 11);
    println!("e = 0: u_max {u:.4}, P(BG(2 h) < 80) = {p:.4} over {n} exact paths");
    assert!((0.045..=0.055).contains(&p), "{p}");

    // With the default drift and a fit standard error of 0.2: beta drawn from its distribution.
    let risk = RiskSettings::default();
    let o = Outlook::new(
        worked_params(),
        StateEstimate { mean_mg_dl: 140.0, var_mg2_dl2: 0.0 },
        20.0,
        0.2,
        None,
        false,
        &risk,
    );
    let u = o.u_max(80.0, 0.05, 2.0);
    let p = monte_carlo_below(&o, u, 2.0, o.e(2.0), 80.0, n, 12);
    let closed = o.u_max_closed_form(80.0, 0.05, 2.0);
    let p_closed = monte_carlo_below(&o, closed, 2.0, o.e(2.0), 80.0, n, 12);
    println!(
        "e(2 h) = {:.3}: u_max {u:.4} (closed form {closed:.4}); P(BG(2 h) < 80) = {p:.4} (closed form {p_closed:.4})",
        o.e(2.0)
    );
    assert!((0.04..=0.06).contains(&p), "R1: the quadrature's bound means what it says: {p}");
    assert!(p_closed < 0.03, "the closed form stacks two worst cases: {p_closed}");
}

/// `risk-aware.md` Revision 2, R1, "Done when": on 20 random cases with sensitivity
/// uncertainty, the realised chance of BG < L at `u_max`, at the time it binds, over 100,000
/// exact paths with beta drawn from its distribution, lies in [0.04, 0.06]; the closed form's
/// realised chance is printed beside it.
#[test]
fn on_20_random_cases_the_realised_chance_at_u_max_is_alpha_by_monte_carlo() {
    let mut rng = ChaCha8Rng::seed_from_u64(2019);
    let risk = RiskSettings::default();
    let mut done = 0;
    while done < 20 {
        let p = Params {
            basal_glucose_mg_dl: rng.random_range(80.0..200.0),
            gamma_per_h: rng.random_range(0.1..1.5),
            sigma_mg_dl: rng.random_range(8.0..40.0),
            beta_mg_dl_per_u: rng.random_range(2.0..30.0),
        };
        let start =
            StateEstimate { mean_mg_dl: rng.random_range(120.0..300.0), var_mg2_dl2: rng.random_range(0.0..50.0) };
        let d = rng.random_range(0.0..80.0);
        let se = rng.random_range(0.05..0.4);
        let hold = [1.0, 2.0, 3.0][rng.random_range(0..3)];
        let o = Outlook::new(p, start, d, se, None, false, &risk);
        let (u, t) = o.u_max_binding(80.0, 0.05, hold + risk.late_margin_h);
        if !(0.5..=25.0).contains(&u) {
            continue; // a case where the bound can matter at the bedside
        }
        let realised = monte_carlo_below_from(&o, u, t, 80.0, 100_000, 100 + done as u64);
        let closed = o.u_max_closed_form(80.0, 0.05, hold + risk.late_margin_h);
        let realised_closed = monte_carlo_below_from(&o, closed.max(0.0), t, 80.0, 100_000, 100 + done as u64);
        println!(
            "case {done:2}: e({t:.2} h) {:.3}, u_max {u:6.3} U/h binding at {t:.2} h: realised {realised:.4}; closed form {closed:6.3} U/h: {realised_closed:.4}",
            o.e(t)
        );
        assert!((0.04..=0.06).contains(&realised), "case {done}: {realised}");
        done += 1;
    }
}

#[test]
fn the_normal_cdf_agrees_with_statrs_and_with_its_own_symmetry_into_the_tails() {
    use statrs::distribution::{ContinuousCDF, Normal};
    let reference = Normal::standard();
    for k in -1200..=1200 {
        let x = k as f64 / 100.0;
        let (ours, theirs) = (normal_cdf(x), reference.cdf(x));
        // Absolute agreement everywhere; relative agreement where the chance is not negligible
        // (statrs is good to about 1e-10: at -2 it is 4.5e-11 off glibc in relative terms, at -3.66 8e-11).
        assert!((ours - theirs).abs() < 1e-10, "x {x}: {ours} against {theirs}");
        if x > -8.5 {
            assert!((ours / theirs - 1.0).abs() < 1e-9, "x {x}: {ours} against {theirs}");
        }
        assert!((ours + normal_cdf(-x) - 1.0).abs() < 1e-15, "x {x}");
    }
    assert!(normal_cdf(-9.0).abs() < f64::MIN_POSITIVE);
    assert!((normal_cdf(9.0) - 1.0).abs() < f64::EPSILON);
    // Tail values from the C library's erfc (glibc), a third implementation.
    for (x, p) in [
        (-2.0, 0.02275013194817922),
        (-4.0, 3.1671241833119965e-05),
        (-6.0, 9.865876450377012e-10),
        (-8.49, 1.0331854986168661e-17),
    ] {
        assert!((normal_cdf(x) / p - 1.0).abs() < 1e-13, "x {x}: {}", normal_cdf(x));
    }
    assert!((normal_cdf(1.0) - 0.841_344_746_068_542_9).abs() < 1e-15);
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
        let o = Outlook::new(p, start, d, se, None, false, &risk);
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
            whole_fit: None,
            innovation_z: Some(z),
            weight_kg: 80.0,
            history: Default::default(),
        })
}

/// The quadrature's `u_max` is a mixture over insulin sensitivity: where the sensitive nodes
/// already put the mean below L, more noise pulls their chance back towards one half, so more
/// noise can *raise* `u_max` a little. Measured here on 2,000 random cases where the cap can
/// bind (u_max 1-50 U/h): 1.5 times sigma raised it in 411 cases (worst +0.65%), 1.5 times P0
/// in 51 (worst +0.17%), 1.5 times omega in none. Held to: omega monotone, the other two never
/// more than 1%. It also counts the cases where the closed form allows more than the quadrature
/// (the spec calls the closed form a valid lower end; measured: 62 of 2,000, by up to 6.9%, all
/// with a small noise beside a large sensitivity spread), which the root find's bracket
/// handles.
#[test]
fn how_far_the_quadratures_u_max_departs_from_monotone_in_sigma_omega_and_p0() {
    use proptest::strategy::ValueTree;
    let mut runner = proptest::test_runner::TestRunner::new_with_rng(
        ProptestConfig::default(),
        proptest::test_runner::TestRng::from_seed(proptest::test_runner::RngAlgorithm::ChaCha, &[7; 32]),
    );
    let risk = RiskSettings::default();
    let (mut cases, mut rises, mut worst) = (0, [0usize; 3], [0.0f64; 3]);
    let (mut stricter, mut stricter_worst) = (0usize, 0.0f64);
    while cases < 2000 {
        let i = arbitrary_inputs().new_tree(&mut runner).unwrap().current();
        let o = Outlook::new(i.params, i.estimate, i.nutrition_mg_dl_per_h, i.se_ln_beta, None, false, &risk);
        let horizon = i.hold_h + risk.late_margin_h;
        let base = o.u_max(risk.low_mg_dl, risk.alpha, horizon);
        if !(1.0..=50.0).contains(&base) {
            continue;
        }
        cases += 1;
        // The spec calls the closed form a valid lower end of the root find; it is not always.
        let closed = o.u_max_closed_form(risk.low_mg_dl, risk.alpha, horizon);
        if closed > base + 2.0 * RATE_TOLERANCE_U_PER_H {
            stricter += 1;
            stricter_worst = stricter_worst.max((closed - base) / base);
        }
        let more_sigma =
            Outlook { params: Params { sigma_mg_dl: i.params.sigma_mg_dl * 1.5, ..i.params }, ..o.clone() };
        let drift = RiskSettings { omega_per_sqrt_h: risk.omega_per_sqrt_h * 1.5, ..risk };
        let more_drift = Outlook::new(i.params, i.estimate, i.nutrition_mg_dl_per_h, i.se_ln_beta, None, false, &drift);
        let more_p0 = Outlook {
            start: StateEstimate { var_mg2_dl2: i.estimate.var_mg2_dl2 * 1.5 + 1.0, ..i.estimate },
            ..o.clone()
        };
        for (k, other) in [more_sigma, more_drift, more_p0].iter().enumerate() {
            let rise = (other.u_max(risk.low_mg_dl, risk.alpha, horizon) - base) / base;
            if rise > 2.0 * RATE_TOLERANCE_U_PER_H / base {
                rises[k] += 1;
                worst[k] = worst[k].max(rise);
            }
        }
    }
    println!(
        "over {cases} cases, u_max rose with 1.5x sigma in {} (worst +{:.2}%), 1.5x omega in {} (worst +{:.2}%), 1.5x P0 in {} (worst +{:.2}%)",
        rises[0],
        100.0 * worst[0],
        rises[1],
        100.0 * worst[1],
        rises[2],
        100.0 * worst[2]
    );
    println!(
        "the quadrature is stricter than the closed form in {stricter} of {cases} cases (worst by {:.2}%)",
        100.0 * stricter_worst
    );
    assert_eq!(rises[1], 0, "more drift never allows more insulin");
    assert!(worst[0] <= 0.01 && worst[2] <= 0.01, "{rises:?} {worst:?}");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 400, rng_seed: proptest::test_runner::RngSeed::Fixed(9), ..ProptestConfig::default() })]

    #[test]
    fn u_max_falls_with_sigma_l_omega_and_p0_and_rises_with_alpha(
        i in arbitrary_inputs(), factor in 1.05..3.0f64, horizon in 0.25..4.5f64,
    ) {
        let risk = RiskSettings::default();
        let o = Outlook::new(i.params, i.estimate, i.nutrition_mg_dl_per_h, i.se_ln_beta, None, false, &risk);
        // The quadrature's u_max falls with L and rises with alpha, to its root tolerance. In
        // sigma, omega and P0 it need not: see the next test. The closed form's monotonicity
        // in all five is exact (the property after it).
        let cap = |o: &Outlook, l: f64, alpha: f64| o.u_max(l, alpha, horizon).max(0.0);
        let base = cap(&o, risk.low_mg_dl, risk.alpha);
        let tol = 2.0 * glycemic_cds::control::RATE_TOLERANCE_U_PER_H + 1e-3 * base.abs();
        // L and alpha: exact in the mixture too.
        prop_assert!(cap(&o, risk.low_mg_dl * factor.min(1.5), risk.alpha) <= base + tol);
        prop_assert!(cap(&o, risk.low_mg_dl, (risk.alpha * factor).min(0.4)) >= base - tol);
    }

    #[test]
    fn the_closed_form_falls_with_sigma_l_omega_and_p0_and_rises_with_alpha(
        i in arbitrary_inputs(), factor in 1.05..3.0f64, horizon in 0.25..4.5f64,
    ) {
        let risk = RiskSettings::default();
        let o = Outlook::new(i.params, i.estimate, i.nutrition_mg_dl_per_h, i.se_ln_beta, None, false, &risk);
        let cap = |o: &Outlook, l: f64, alpha: f64| o.u_max_closed_form(l, alpha, horizon).max(0.0);
        let base = cap(&o, risk.low_mg_dl, risk.alpha);
        let tol = 1e-9 * (1.0 + base.abs());
        let more_sigma = Outlook { params: Params { sigma_mg_dl: i.params.sigma_mg_dl * factor, ..i.params }, ..o.clone() };
        prop_assert!(cap(&more_sigma, risk.low_mg_dl, risk.alpha) <= base + tol);
        prop_assert!(cap(&o, risk.low_mg_dl * factor.min(1.5), risk.alpha) <= base + tol);
        let more_drift = RiskSettings { omega_per_sqrt_h: risk.omega_per_sqrt_h * factor, ..risk };
        let o_drift = Outlook::new(i.params, i.estimate, i.nutrition_mg_dl_per_h, i.se_ln_beta, None, false, &more_drift);
        prop_assert!(cap(&o_drift, risk.low_mg_dl, risk.alpha) <= base + tol);
        let more_p0 = Outlook { start: StateEstimate { var_mg2_dl2: i.estimate.var_mg2_dl2 * factor + 1.0, ..i.estimate }, ..o.clone() };
        prop_assert!(cap(&more_p0, risk.low_mg_dl, risk.alpha) <= base + tol);
        prop_assert!(cap(&o, risk.low_mg_dl, (risk.alpha * factor).min(0.4)) >= base - tol);
    }

    #[test]
    fn the_rate_rises_by_the_step_limit_unless_the_floor_sets_it_and_never_passes_the_caps(i in arbitrary_inputs()) {
        let risk = RiskSettings::default();
        let a = risk_bounded_lqg(&i, LqrWeights::default(), &risk, &Envelope::default());
        let u_prev = i.previous_rate_u_per_h;
        // R5: u_prev + max(3, 0.5 u_prev), which only the hyperglycaemia floor may pass, and
        // then the next check is within the hour.
        if a.rate_u_per_h > u_prev + 3.0f64.max(0.5 * u_prev) + 1e-9 {
            prop_assert!(a.guards.iter().any(|g| g.code() == "hyperglycaemia_floor"), "{} after {}", a.rate_u_per_h, u_prev);
            prop_assert!(a.next_check_after_h <= 1.0 + 1e-9, "{}", a.next_check_after_h);
        }
        if let Some(b) = a.bounds() {
            prop_assert!(a.rate_u_per_h == 0.0 || a.rate_u_per_h <= b.u_max + 1e-9, "{} > u_max {}", a.rate_u_per_h, b.u_max);
        }
        let surprise = i.innovation_z.is_some_and(|z| z < -risk.surprise_sd);
        let mut start = i.estimate;
        if let Some(g) = i.dextrose_g {
            start.mean_mg_dl += glycemic_cds::units::dextrose_rise_mg_dl(g, i.weight_kg);
        }
        let o = Outlook::new(i.params, start, i.nutrition_mg_dl_per_h, i.se_ln_beta, None, surprise, &risk);
        let u_eq = o.u_eq(risk.equilibrium_floor_mg_dl, i.hold_h);
        prop_assert!(a.rate_u_per_h == 0.0 || a.rate_u_per_h <= u_eq + 1e-9, "{} > u_eq {}", a.rate_u_per_h, u_eq);
        prop_assert!((0.0..=25.0).contains(&a.rate_u_per_h));
        let tenths = a.rate_u_per_h * 10.0;
        prop_assert!((tenths - tenths.round()).abs() < 1e-6);
        prop_assert!(a.next_check_after_h <= i.hold_h + 1e-9 && a.next_check_after_h >= 0.25 - 1e-9);
        if surprise { prop_assert!(a.next_check_after_h <= 1.0 + 1e-9); }
        if i.latest_bg_mg_dl < 100.0 { prop_assert!(a.rate_u_per_h == 0.0); }
        // R2 by brute force: the check chosen keeps the low side at every grid time up to it
        // plus the margin (and the high side while the mean rises), and no later candidate
        // up to the one chosen from does.
        if a.bounds().is_some_and(|b| b.u_max >= 0.0) {
            let keeps = |c: f64| {
                grid(c + risk.late_margin_h).into_iter().all(|t| o.p_below(t, a.rate_u_per_h, risk.low_mg_dl) <= risk.alpha + 1e-9)
                    && (!o.rising(a.rate_u_per_h) || o.p_above(c, a.rate_u_per_h, risk.high_mg_dl) <= 0.05)
            };
            let c = a.next_check_after_h;
            if c > 0.25 + 1e-9 {
                prop_assert!(keeps(c), "the check at {c} h breaks the constraint");
            }
            for later in [0.25, 0.5, 1.0, 2.0].into_iter().filter(|&x| x > c + 1e-9 && x <= a.hold_interval_h.min(if surprise { 1.0 } else { f64::INFINITY }) + 1e-9) {
                if a.guards.iter().all(|g| g.code() != "hyperglycaemia_floor") {
                    prop_assert!(!keeps(later), "a later check at {later} h keeps the constraint, {c} h chosen");
                }
            }
        }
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

/// A map that moves every logit by `shift`, known exactly (no sampling spread).
fn shifting_map(shift: f64) -> glycemic_cds::control::LogisticMap {
    glycemic_cds::control::LogisticMap { intercept: shift, slope: 1.0, covariance: [0.0; 3], pairs: 0, events: 0 }
}

#[test]
fn with_a_wards_recalibration_the_bound_holds_the_shown_figure_at_alpha() {
    use glycemic_cds::control::{ControllerDetail, Recalibration};
    // The worked case with the equilibrium cap out of the way, so that the chance constraint
    // sets the rate; the map acts on P(BG < 80), the constraint's limit.
    let plain = RiskSettings { omega_per_sqrt_h: 0.0, equilibrium_floor_mg_dl: 40.0, ..RiskSettings::default() };
    let inputs = worked_inputs(20.0);
    let u_max = |risk: &RiskSettings| match risk_bounded_lqg(&inputs, LqrWeights::default(), risk, &Envelope::default())
        .detail
    {
        ControllerDetail::RiskBounded { bounds, .. } => bounds.u_max,
        other => panic!("{other:?}"),
    };
    let horizon = inputs.hold_h + plain.late_margin_h;
    let base = u_max(&plain);
    for (shift, name) in [(-(2f64.ln()), "figures halved"), (2f64.ln(), "figures doubled")] {
        let map = shifting_map(shift);
        let risk = RiskSettings { recalibration: Some(Recalibration { below_70: None, below_80: Some(map) }), ..plain };
        let bound = u_max(&risk);
        let o = Outlook::new(inputs.params, inputs.estimate, 20.0, 0.0, None, false, &risk);
        // The bound is the model's own at alpha through the inverse ...
        let model_alpha = map.inverse(risk.alpha);
        assert!((bound - o.u_max(80.0, model_alpha, horizon)).abs() < 1e-9, "{name}");
        assert!((risk.model_alpha() - model_alpha).abs() < 1e-15);
        // ... and there the shown figure (the largest over the grid, through the map) is alpha,
        // where the model's own chance is the inverse.
        let shown = risk_figures(&o, &StepFunction::constant(bound), inputs.hold_h, risk.late_margin_h);
        let raw = risk_figures(&o.beta_only(), &StepFunction::constant(bound), inputs.hold_h, risk.late_margin_h);
        println!(
            "{name}: u_max {bound:.3} (without a map {base:.3}); shown P(<80) {:.4}, the model's {:.4}",
            shown.p_below_80, raw.p_below_80
        );
        assert!((shown.p_below_80 - risk.alpha).abs() < 2e-3, "{name}: {}", shown.p_below_80);
        assert!((raw.p_below_80 - model_alpha).abs() < 4e-3, "{name}: {}", raw.p_below_80);
        // The 70 figure has no map here and is the model's.
        assert!((shown.p_below_70 - raw.p_below_70).abs() < 1e-15);
        if shift < 0.0 {
            assert!(bound > base + 0.1, "{bound} {base}");
        } else {
            assert!(bound < base - 0.1, "{bound} {base}");
        }
    }
}

#[test]
fn a_recalibration_with_its_band_loosens_the_bound_at_most_twofold_and_never_checks_later() {
    use glycemic_cds::control::{ControllerDetail, LogisticMap, Recalibration};
    let plain = RiskSettings { omega_per_sqrt_h: 0.0, equilibrium_floor_mg_dl: 40.0, ..RiskSettings::default() };
    let inputs = worked_inputs(20.0);
    let advise = |risk: &RiskSettings| risk_bounded_lqg(&inputs, LqrWeights::default(), risk, &Envelope::default());
    let u_max = |risk: &RiskSettings| match advise(risk).detail {
        ControllerDetail::RiskBounded { bounds, .. } => bounds.u_max,
        other => panic!("{other:?}"),
    };
    let with = |map: LogisticMap| RiskSettings {
        recalibration: Some(Recalibration { below_70: None, below_80: Some(map) }),
        ..plain
    };
    let horizon = inputs.hold_h + plain.late_margin_h;
    let o = Outlook::new(inputs.params, inputs.estimate, 20.0, 0.0, None, false, &plain);
    // A fitted map's band: the figures a third of the model's at the point fit, its band above.
    let banded =
        LogisticMap { intercept: -(3f64.ln()), slope: 1.0, covariance: [0.09, -0.01, 0.004], pairs: 5000, events: 40 };
    banded.check().unwrap();
    let risk = with(banded);
    let model_alpha = risk.model_alpha();
    assert!(model_alpha > plain.alpha && model_alpha <= 2.0 * plain.alpha + 1e-15, "{model_alpha}");
    // The band lies above the point fit, so the model's accepted chance is below 3 alpha.
    assert!((banded.apply(model_alpha) - plain.alpha).abs() < 1e-9 || model_alpha >= 2.0 * plain.alpha - 1e-15);
    assert!((u_max(&risk) - o.u_max(80.0, model_alpha, horizon)).abs() < 1e-9);
    // A map that says the model over-states 20-fold is held at twice alpha.
    let twenty = LogisticMap { intercept: -(20f64.ln()), covariance: [0.0; 3], ..banded };
    assert!((with(twenty).model_alpha() - 2.0 * plain.alpha).abs() < 1e-15);
    assert!((u_max(&with(twenty)) - o.u_max(80.0, 2.0 * plain.alpha, horizon)).abs() < 1e-9);
    // One that says the model under-states: a lower bound and a check no later than without.
    let doubling = LogisticMap { intercept: 2f64.ln(), covariance: [0.0; 3], ..banded };
    let (tight, loose) = (advise(&with(doubling)), advise(&plain));
    assert!(tight.rate_u_per_h <= loose.rate_u_per_h);
    assert!(tight.next_check_after_h <= loose.next_check_after_h + 1e-12);
    println!(
        "model alpha {model_alpha:.4} (banded), next check {} h with the doubling map, {} h without",
        tight.next_check_after_h, loose.next_check_after_h
    );
    // A settings file may not carry a map for a limit it was not fitted on.
    let elsewhere = RiskSettings { low_mg_dl: 100.0, ..with(banded) };
    assert!(elsewhere.check().unwrap_err().contains("low_mg_dl"));
    with(banded).check().unwrap();
}
