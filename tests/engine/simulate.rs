//! The in-silico trial end to end: a small trial through the library checks the invariants of
//! every arm; the binary gives byte-identical files for a seed whatever the thread count.

use std::process::Command;

use glycemic_cds::advice::AdviceSettings;
use glycemic_cds::control::{Controller, ControllerKind};
use glycemic_cds::evaluation::trial_summary::summarise;
use glycemic_cds::protocol::Charts;
use glycemic_cds::sim::cohort::{CohortSettings, WINDOW_H, generate};
use glycemic_cds::sim::trial::{Measurement, run_patient};

#[test]
fn a_small_trial_keeps_every_invariant() {
    let cohort = generate(CohortSettings {
        patients: 20,
        groups: 4,
        seed: 11,
        meter_cv: 0.05,
        si_drift: 0.3,
        counter_regulation_per_min: 0.0,
    });
    let charts = Charts::shipped();
    let controllers: Vec<AdviceSettings> = ControllerKind::ALL
        .into_iter()
        .map(|k| AdviceSettings { controller: Controller::of_kind(k), ..AdviceSettings::default() })
        .collect();
    for id in ["A", "B"] {
        let chart = charts.get(id).unwrap();
        let outcomes: Vec<_> = cohort
            .patients
            .iter()
            .map(|p| {
                run_patient(p, &cohort.schedules[p.group], chart, &controllers, Measurement::with_noise(0.05)).unwrap()
            })
            .collect();
        assert_eq!(outcomes.len(), 20);
        for o in &outcomes {
            assert_eq!(o.controller_arms.len(), 2);
            let arms = std::iter::once(&o.protocol_arm).chain(o.controller_arms.iter().map(|a| &a.arm));
            for arm in arms {
                assert!(!arm.eval_times_h.is_empty(), "patient {} has evaluations", o.id);
                assert_eq!(arm.eval_times_h.len(), arm.eval_bg_mg_dl.len());
                assert!(arm.eval_times_h.iter().all(|&t| t > WINDOW_H && t <= 2.0 * WINDOW_H + 1e-9), "inside the ETW");
                assert!(arm.eval_times_h.windows(2).all(|w| w[1] > w[0]));
                assert!(arm.interventions.iter().all(|i| i.t_h >= WINDOW_H - 1e-9 && i.t_h < 2.0 * WINDOW_H));
            }
            for c in &o.controller_arms {
                let arm = &c.arm;
                // The controller's own rates are capped; where it was unavailable the arm
                // followed the chart, whose rates are the chart's.
                for i in arm.interventions.iter().filter(|i| !i.fallback) {
                    assert!(
                        (0.0..=25.0).contains(&i.rate_u_per_h),
                        "{} rate {} outside [0, 25]",
                        c.controller,
                        i.rate_u_per_h
                    );
                    if c.controller == ControllerKind::RiskBounded {
                        // R5: a rise of at most max(3, half the rate in force), which only the
                        // hyperglycaemia floor may pass, and then BG is checked within the hour.
                        let before = arm.insulin_u_per_h.value_at(i.t_h - 1e-6);
                        if i.rate_u_per_h > before + 3.0f64.max(0.5 * before) + 1e-9 {
                            let next = i.next_check_h.unwrap();
                            assert!(
                                next <= 1.0 + 1e-9,
                                "past the step limit ({} after {before}) with a check in {next} h",
                                i.rate_u_per_h
                            );
                        }
                    }
                }
                // Every arm ends at the same time; a controller arm intervenes at least where
                // the chart did (the risk-bounded one also at its earlier checks).
                assert!((o.protocol_arm.eval_times_h.last().unwrap() - arm.eval_times_h.last().unwrap()).abs() < 1e-9);
                assert!(arm.interventions.len() >= o.protocol_arm.interventions.len());
                let times: Vec<f64> = arm.interventions.iter().map(|i| i.t_h).collect();
                for i in &o.protocol_arm.interventions {
                    assert!(
                        times.iter().any(|t| (t - i.t_h).abs() < 1e-9),
                        "protocol time {} in the {} arm",
                        i.t_h,
                        c.controller
                    );
                }
                // A forecast is checked against every measurement that followed a controller's own
                // decision with a forecast.
                assert!(arm.forecasts.len() <= arm.eval_bg_mg_dl.len());
                assert!(
                    arm.forecasts.iter().all(|f| (0.0..=1.0).contains(&f.pit) && (0.0..=1.0).contains(&f.p_below_80))
                );
            }
        }
        let refs: Vec<_> = outcomes.iter().collect();
        let s = summarise(id, chart.target_mg_dl(), &refs, &ControllerKind::ALL);
        assert_eq!(s.patients, 20);
        for c in &s.controllers {
            assert!(c.minimum.ci95_low <= c.minimum.mean && c.minimum.mean <= c.minimum.ci95_high);
            let counted: usize = c.regions.mean.values().sum();
            assert_eq!(counted, 20, "every patient's mean is in one region");
            let binned: usize = c.calibration.reliability.iter().map(|b| b.n).sum();
            assert_eq!(binned, c.calibration.forecasts);
        }
        let share: f64 = s.protocol_arm.all_bg_share.values().sum();
        assert!((share - 1.0).abs() < 1e-9);
    }
}

#[test]
fn the_same_seed_gives_byte_identical_files_with_any_thread_count() {
    let base = std::env::temp_dir().join(format!("gcds-sim-{}", std::process::id()));
    let run = |threads: &str, dir: &str| {
        let out = base.join(dir);
        let status = Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
            .args(["simulate", "--patients", "24", "--groups", "6", "--seed", "5", "--threads", threads, "--out"])
            .arg(&out)
            .output()
            .unwrap();
        assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
        assert!(String::from_utf8_lossy(&status.stdout).contains("| minimum BG |"));
        out
    };
    let (one, two) = (run("1", "t1"), run("2", "t2"));
    for f in ["summary.json", "patients.csv", "figure3-A.svg", "figure3-B.svg", "traces-A.svg", "traces-B.svg"] {
        let (a, b) = (std::fs::read(one.join(f)).unwrap(), std::fs::read(two.join(f)).unwrap());
        assert!(!a.is_empty(), "{f} written");
        assert!(a == b, "{f} differs between 1 and 2 threads");
    }
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(one.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["cohort"]["seed"], 5);
    assert_eq!(summary["protocols"].as_array().unwrap().len(), 2);
    assert_eq!(summary["protocols"][0]["patients"], 24);
    let rows = std::fs::read_to_string(one.join("patients.csv")).unwrap().lines().count();
    assert_eq!(rows, 1 + 24 * 2 * 3, "a row per patient, chart and arm");
    std::fs::remove_dir_all(base).ok();
}

#[test]
fn the_papers_controller_in_the_papers_envelope_reproduces_the_trial_tables_from_before_the_risk_bounded_one() {
    let out = std::env::temp_dir().join(format!("gcds-sim-paper-{}", std::process::id()));
    let status = Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
        .args(["simulate", "--patients", "200", "--groups", "20", "--seed", "1", "--controller", "paper"])
        .args(["--envelope", "paper", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let now = std::fs::read_to_string(out.join("table.md")).unwrap();
    let before = std::fs::read_to_string(format!("{}/docs/trial/paper/table.md", env!("CARGO_MANIFEST_DIR"))).unwrap();
    // The tables of that version, then the ones added since (arms, calibration).
    assert!(now.starts_with(&before), "--controller paper changed the paper's tables:\n{now}");
    assert!(now[before.len()..].contains("| chart | arm | forecasts |"));
    std::fs::remove_dir_all(out).ok();
}

/// What each of the trial's decisions would show as a CDS card (`info`, `warning`,
/// `critical`), and why: every decision of the risk-bounded arm (the service's default) put
/// through the same path as a CDS call (advice, wire form, `cds::indicator`). The README's table
/// is this test's output:
/// `cargo test --release --test engine simulate::card_indicators -- --ignored --nocapture`.
#[test]
#[ignore]
fn card_indicators_over_the_trials_decisions() {
    use rayon::prelude::*;
    use std::collections::BTreeMap;
    let charts = Charts::shipped();
    let settings = AdviceSettings::default();
    println!("| cohort | decisions | info | warning | critical | why warning (decisions) | why critical |");
    println!("|---|---|---|---|---|---|---|");
    for (name, meter_cv, si_drift) in [("nominal", 0.0, 0.0), ("si-drift 0.15, meter CV 5%", 0.05, 0.15)] {
        let cohort = generate(CohortSettings {
            patients: 200,
            groups: 20,
            seed: 1,
            meter_cv,
            si_drift,
            counter_regulation_per_min: 0.0,
        });
        let mut counts: BTreeMap<&str, usize> = BTreeMap::new();
        let mut warning_why: BTreeMap<String, usize> = BTreeMap::new();
        let mut critical_why: BTreeMap<String, usize> = BTreeMap::new();
        for id in ["A", "B"] {
            let chart = charts.get(id).unwrap();
            let cards: Vec<(&str, Vec<String>)> = cohort
                .patients
                .par_iter()
                .flat_map_iter(|p| {
                    let out = run_patient(
                        p,
                        &cohort.schedules[p.group],
                        chart,
                        &[settings],
                        Measurement { keep_windows: true, ..Measurement::with_noise(meter_cv) },
                    )
                    .unwrap();
                    let arm = out.controller_arm(ControllerKind::RiskBounded).unwrap().clone();
                    arm.windows
                        .into_iter()
                        .map(|w| {
                            let a = glycemic_cds::advice::advise(&w, chart, &settings).unwrap();
                            let rec =
                                glycemic_cds::wire::Recommendation::new(&w, chart, &a, &settings, &Default::default());
                            let bg = w.latest_glucose().map(|g| g.glucose_mg_dl);
                            let indicator = glycemic_cds::cds::indicator(&rec, bg, true, false);
                            let mut why = Vec::new();
                            if bg.is_some_and(|g| g < 70.0) {
                                why.push("BG < 70".to_string());
                            }
                            if rec.protocol.dextrose_g.is_some() {
                                why.push("dextrose".to_string());
                            }
                            if let glycemic_cds::wire::LqgSection::Unavailable { reason, .. } = &rec.lqg {
                                why.push(reason.clone());
                            }
                            for w in &rec.warnings {
                                if w.code == "parameter_at_bound" {
                                    // Which parameter: "... (gamma_per_h at 3) ...".
                                    let at = w.message.split('(').nth(1).and_then(|r| r.split(')').next());
                                    why.push(format!("parameter_at_bound ({})", at.unwrap_or("?")));
                                } else if glycemic_cds::cds::LIMITING_WARNINGS.contains(&w.code.as_str()) {
                                    why.push(w.code.clone());
                                }
                            }
                            (indicator, why)
                        })
                        .collect::<Vec<_>>()
                })
                .collect();
            for (indicator, why) in cards {
                *counts.entry(indicator).or_default() += 1;
                let table = if indicator == "critical" { &mut critical_why } else { &mut warning_why };
                if indicator != "info" {
                    for w in why {
                        *table.entry(w).or_default() += 1;
                    }
                }
            }
        }
        let total: usize = counts.values().sum();
        assert!(total > 1000, "{total} decisions: the trial kept its windows");
        let share = |k: &str| {
            let n = counts.get(k).copied().unwrap_or(0);
            format!("{n} ({:.1}%)", 100.0 * n as f64 / total as f64)
        };
        let list = |m: &BTreeMap<String, usize>| {
            let mut v: Vec<_> = m.iter().collect();
            v.sort_by(|a, b| b.1.cmp(a.1));
            v.iter().map(|(k, n)| format!("{k} {n}")).collect::<Vec<_>>().join(", ")
        };
        println!(
            "| {name} | {total} | {} | {} | {} | {} | {} |",
            share("info"),
            share("warning"),
            share("critical"),
            list(&warning_why),
            list(&critical_why)
        );
    }
}

/// `risk-aware.md` R3: `calibrate` learns the same omega from a trial's windows file as from
/// the audit log of a service that was sent those windows; and the windows the trial writes
/// are, once validated, the windows its decisions were made on.
#[test]
fn calibrate_reads_the_same_pairs_from_a_windows_file_and_from_the_audit_log() {
    let dir = std::env::temp_dir().join(format!("glycemic-cds-calibrate-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let bin = env!("CARGO_BIN_EXE_glycemic-cds");
    let run = |args: &[&str]| {
        let out = Command::new(bin).args(args).output().unwrap();
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    let trial = dir.join("trial");
    run(&[
        "simulate",
        "--patients",
        "12",
        "--groups",
        "3",
        "--seed",
        "5",
        "--si-drift",
        "0.3",
        "--charts",
        "A",
        "--controller",
        "risk-bounded",
        "--write-windows",
        "--output",
        trial.to_str().unwrap(),
    ]);
    let windows = trial.join("windows.jsonl");
    let from_file = dir.join("from-file.json");
    let cases = dir.join("cases.csv");
    let printed = run(&[
        "calibrate",
        "--input",
        windows.to_str().unwrap(),
        "--output",
        from_file.to_str().unwrap(),
        "--write-cases",
        cases.to_str().unwrap(),
    ]);
    assert!(printed.contains("PIT histogram") && printed.contains("Reliability of P(BG < 80)"), "{printed}");
    // The cases file: one row a pair, sorted by the fitted figure, whose outcomes and mean
    // fitted figure are the fitted spread's own assessment in the settings file.
    let settings: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&from_file).unwrap()).unwrap();
    let text = std::fs::read_to_string(&cases).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("p70_before,p80_before,p70_fitted,p80_fitted,below_70,below_80"));
    let rows: Vec<Vec<f64>> = lines.map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    assert_eq!(rows.len() as u64, settings["provenance"]["pairs"].as_u64().unwrap());
    assert!(rows.windows(2).all(|w| w[0][3] <= w[1][3]), "rows sorted by p80_fitted");
    assert!(rows.iter().all(|r| r.len() == 6 && r[..4].iter().all(|p| (0.0..=1.0).contains(p)) && r[4] <= r[5]));
    let spread_only = &settings["calibration"]["spread_only"];
    let n = rows.len() as f64;
    let mean_80 = rows.iter().map(|r| r[3]).sum::<f64>() / n;
    let below_80 = rows.iter().map(|r| r[5]).sum::<f64>() / n;
    assert!((mean_80 - spread_only["mean_predicted"][1].as_f64().unwrap()).abs() < 1e-9, "{mean_80} {spread_only}");
    assert!((below_80 - spread_only["observed"][1].as_f64().unwrap()).abs() < 1e-12);

    // The same windows through the service, into a SQLite audit log.
    let db = format!("sqlite://{}", dir.join("audit.db").display());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let text = std::fs::read_to_string(&windows).unwrap();
    rt.block_on(async {
        glycemic_cds::store::migrate(&db).await.unwrap();
        let (store, writer) =
            glycemic_cds::store::open(&db, glycemic_cds::store::Opening::CreateIfMissing).await.unwrap();
        let service = glycemic_cds::service::Service::new(
            store,
            glycemic_cds::service::Engine::new(Charts::shipped(), AdviceSettings::default()),
        );
        let caller = glycemic_cds::service::Caller {
            key_id: "test".into(),
            role: glycemic_cds::keys::Role::Integration,
            user: None,
        };
        for (k, line) in text.lines().enumerate() {
            let request: serde_json::Value = serde_json::from_str(line).unwrap();
            let at = time::OffsetDateTime::parse(
                request["decision_time"].as_str().unwrap(),
                &time::format_description::well_known::Rfc3339,
            )
            .unwrap();
            let ctx = glycemic_cds::service::RequestContext { request_id: format!("r{k}"), idempotency_key: None };
            service.recommend(&caller, ctx, line.as_bytes().to_vec(), at + time::Duration::minutes(1)).await.unwrap();
        }
        drop(service);
        writer.await.ok();
    });
    let from_log = dir.join("from-log.json");
    run(&["calibrate", "--database", &db, "--output", from_log.to_str().unwrap()]);

    let read = |p: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let (a, b) = (read(&from_file), read(&from_log));
    let omega = |v: &serde_json::Value| v["risk"]["omega_per_sqrt_h"].as_f64().unwrap();
    assert!(a["provenance"]["pairs"].as_u64().unwrap() >= 100, "{}", a["provenance"]);
    assert_eq!(a["provenance"]["pairs"], b["provenance"]["pairs"]);
    assert_eq!(a["provenance"]["source"], "windows file windows.jsonl");
    assert_eq!(b["provenance"]["source"], "audit log");
    assert!((omega(&a) - omega(&b)).abs() <= 0.1 * omega(&a).max(1e-3), "{} vs {}", omega(&a), omega(&b));
    // Under the default spread (the whole fit's) its share of the covariance is learned too, on
    // the same grid from the same pairs.
    assert_eq!(a["risk"]["covariance_scale"], b["risk"]["covariance_scale"]);

    // The file loads as --risk-settings; a second calibrate refuses to overwrite it.
    let out = Command::new(bin)
        .args(["calibrate", "--input", windows.to_str().unwrap(), "--output", from_file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("--force"));
    let again = dir.join("again.json");
    run(&[
        "calibrate",
        "--input",
        windows.to_str().unwrap(),
        "--risk-settings",
        from_file.to_str().unwrap(),
        "--output",
        again.to_str().unwrap(),
    ]);
    let c = read(&again);
    let before = c["calibration"]["before"]["omega_per_sqrt_h"].as_f64().unwrap();
    assert!((before - omega(&a)).abs() < 1e-12, "the loaded omega is the one assessed before");
    // A loaded recalibration is assessed as shown; the one learned again is fitted on the
    // model's own figures, so it does not depend on the map in force (the pairs are the same).
    assert_eq!(c["calibration"]["before"]["recalibrated"].as_bool(), Some(a["risk"].get("recalibration").is_some()));
    assert_eq!(c["risk"].get("recalibration"), a["risk"].get("recalibration"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_trials_windows_validate_to_the_windows_it_decided_on() {
    let cohort = generate(CohortSettings {
        patients: 6,
        groups: 2,
        seed: 3,
        meter_cv: 0.05,
        si_drift: 0.15,
        counter_regulation_per_min: 0.0,
    });
    let charts = Charts::shipped();
    let settings = [AdviceSettings::default()];
    let measurement = Measurement { keep_windows: true, ..Measurement::with_noise(0.05) };
    let mut compared = 0;
    for p in &cohort.patients {
        for id in ["A", "B"] {
            let o =
                run_patient(p, &cohort.schedules[p.group], charts.get(id).unwrap(), &settings, measurement).unwrap();
            let arm = &o.controller_arms[0].arm;
            assert_eq!(arm.windows.len(), arm.requests.len());
            for (w, r) in arm.windows.iter().zip(&arm.requests) {
                let v = glycemic_cds::window::Window::from_request(r.clone(), &charts).unwrap();
                assert_eq!(v.decision_time, w.decision_time);
                // Readings within one second of each other are one record, the later.
                let mut g = w.data.glucose.clone();
                g.dedup_by(|later, earlier| {
                    let same = (later.t_h - earlier.t_h).abs() < 1.0 / 3600.0;
                    if same {
                        *earlier = *later;
                    }
                    same
                });
                // Then readings within a minute of a group's first are one, their mean at the
                // first's time (`spec/clinical-safety.md` S6).
                let mut merged: Vec<(f64, Vec<f64>)> = Vec::new();
                for o in &g {
                    match merged.last_mut() {
                        // The request's clock has whole seconds.
                        Some((t, values))
                            if ((o.t_h - *t) * 3600.0).round() / 3600.0
                                < glycemic_cds::window::SAME_MINUTE_H - 1e-9 =>
                        {
                            values.push(o.glucose_mg_dl)
                        }
                        _ => merged.push((o.t_h, vec![o.glucose_mg_dl])),
                    }
                }
                let g: Vec<glycemic_cds::model::Observation> = merged
                    .into_iter()
                    .map(|(t_h, v)| glycemic_cds::model::Observation {
                        t_h,
                        glucose_mg_dl: v.iter().sum::<f64>() / v.len() as f64,
                    })
                    .collect();
                assert_eq!(v.data.glucose.len(), g.len());
                for (x, y) in v.data.glucose.iter().zip(&g) {
                    assert!((x.t_h - y.t_h).abs() < 1e-3 && (x.glucose_mg_dl - y.glucose_mg_dl).abs() < 1e-9);
                }
                for k in 0..=96 {
                    let t = -24.0 + 0.25 * k as f64 + 0.01;
                    let (a, b) = (v.data.insulin_u_per_h.value_at(t), w.data.insulin_u_per_h.value_at(t));
                    assert!((a - b).abs() < 1e-9, "insulin at {t}: {a} vs {b}");
                    let (a, b) = (v.data.nutrition_mg_dl_per_h.value_at(t), w.data.nutrition_mg_dl_per_h.value_at(t));
                    assert!((a - b).abs() < 1e-6, "nutrition at {t}: {a} vs {b}");
                }
                compared += 1;
            }
        }
    }
    assert!(compared > 100, "{compared}");
}

/// New admissions: the chart doses from admission, the controller arms take over at the chart's
/// first check at or after K hours from the same records, every arm is judged after the switch,
/// and the controller's first windows hold only those hours of data.
#[test]
fn an_admission_trial_switches_after_k_hours_and_judges_every_arm_after_it() {
    use glycemic_cds::sim::trial::run_admission;
    let cohort = generate(CohortSettings {
        patients: 12,
        groups: 3,
        seed: 13,
        meter_cv: 0.05,
        si_drift: 0.0,
        counter_regulation_per_min: 0.0,
    });
    let charts = Charts::shipped();
    let (_, prior) = glycemic_cds::model::PriorFile::parse(
        &std::fs::read(format!("{}/examples/prior-ward.json", env!("CARGO_MANIFEST_DIR"))).unwrap(),
    )
    .unwrap();
    let plain = AdviceSettings { controller: Controller::of_kind(ControllerKind::RiskBounded), ..Default::default() };
    let with_prior = plain.with_prior(prior);
    let k = 4.0;
    let (mut advised_early_with_prior, mut advised_early_without) = (0, 0);
    for p in &cohort.patients {
        let chart = charts.get("A").unwrap();
        let measurement = Measurement { keep_windows: true, ..Measurement::with_noise(0.05) };
        let a = run_admission(p, &cohort.schedules[p.group], chart, &[plain], measurement, k).unwrap();
        let b = run_admission(p, &cohort.schedules[p.group], chart, &[with_prior], measurement, k).unwrap();
        // The chart's arm does not depend on the controller's settings.
        assert_eq!(a.protocol_arm, b.protocol_arm);
        assert_eq!(a.training_bg, b.training_bg);
        let switch = a.protocol_arm.interventions.first().unwrap().t_h;
        assert!(switch >= k - 1e-9 && switch < k + 4.0, "the switch at {switch} h");
        assert!(a.training_bg.iter().all(|o| o.t_h <= switch + 1e-9) && a.training_bg[0].t_h.abs() < 1e-12);
        for o in [&a, &b] {
            let arm = &o.controller_arms[0].arm;
            assert!((arm.interventions[0].t_h - switch).abs() < 1e-9, "the controller starts at the switch");
            let arms = [&o.protocol_arm, arm];
            for arm in arms {
                assert!(arm.eval_times_h.iter().all(|&t| t > switch && t <= k + WINDOW_H + 1e-9));
                assert!(!arm.eval_bg_mg_dl.is_empty());
            }
            // The first decision's window holds the hours since admission only.
            let w = &arm.windows[0];
            assert!(glycemic_cds::advice::glucose_span_h(w) <= switch + 1e-9);
        }
        advised_early_without += usize::from(!a.controller_arms[0].arm.interventions[0].fallback);
        advised_early_with_prior += usize::from(!b.controller_arms[0].arm.interventions[0].fallback);
    }
    // Without a prior 4 h is too little data (12 h needed); with one the controller advises.
    assert_eq!(advised_early_without, 0);
    assert!(advised_early_with_prior >= 10, "{advised_early_with_prior} of 12 advised at the switch");
}

/// `--no-bg-at-feed-changes`: the controller arms still decide at every nutrition change, but
/// take a BG only at the chart's times, at the checks they ask for and at the end; the BG at a
/// nutrition change is still read and scored, never shown to the controller and not counted as
/// a check. With the paper's design they measure there. Both on the same patients.
#[test]
fn without_bg_at_feed_changes_the_arms_decide_there_but_measure_only_where_the_chart_or_the_model_asks() {
    fn near(x: f64, set: impl IntoIterator<Item = f64>) -> bool {
        set.into_iter().any(|y| (x - y).abs() < 1e-6)
    }
    let cohort = generate(CohortSettings {
        patients: 8,
        groups: 4,
        seed: 21,
        meter_cv: 0.05,
        si_drift: 0.15,
        counter_regulation_per_min: 0.0,
    });
    let charts = Charts::shipped();
    let settings = [AdviceSettings::default()];
    let chart = charts.get("A").unwrap();
    let (mut feed_only, mut fewer) = (0, 0);
    for p in &cohort.patients {
        let schedule = &cohort.schedules[p.group];
        let paper = run_patient(p, schedule, chart, &settings, Measurement::with_noise(0.05)).unwrap();
        let forecast = Measurement { bg_at_feed_changes: false, keep_windows: true, ..Measurement::with_noise(0.05) };
        let o = run_patient(p, schedule, chart, &settings, forecast).unwrap();
        let chart_times: Vec<f64> = o.protocol_arm.interventions.iter().map(|i| i.t_h).collect();
        let final_h = *o.protocol_arm.eval_times_h.last().unwrap();
        let feeds: Vec<f64> = schedule
            .feed_ml_per_h
            .change_times_between(WINDOW_H, final_h)
            .filter(|&f| !near(f, chart_times.iter().copied()))
            .collect();
        let arm = &o.controller_arms[0].arm;
        // Every decision time of the chart and every nutrition change is still decided at.
        for &t in chart_times.iter().chain(&feeds) {
            assert!(near(t, arm.interventions.iter().map(|i| i.t_h)), "patient {}: no decision at {t}", p.id);
        }
        // The BG at each nutrition change is scored, not measured: no window the controller
        // decided on holds it.
        assert_eq!(arm.scored_unmeasured, feeds.len(), "patient {}", p.id);
        for &f in &feeds {
            assert!(near(f, arm.eval_times_h.iter().copied()), "patient {}: the BG at {f} is scored", p.id);
            // One window a decision, in order; its BG times are relative to the decision.
            assert_eq!(arm.windows.len(), arm.interventions.len());
            for (w, i) in arm.windows.iter().zip(&arm.interventions) {
                assert!(
                    !near(f - i.t_h, w.data.glucose.iter().map(|o| o.t_h)),
                    "patient {}: the controller saw the BG at the feed change at {f}",
                    p.id
                );
            }
        }
        // With the paper's design the nutrition changes are measured, and are checks.
        let paper_arm = &paper.controller_arms[0].arm;
        assert_eq!(paper_arm.scored_unmeasured, 0);
        for &f in &feeds {
            assert!(near(f, paper_arm.eval_times_h.iter().copied()), "patient {}: the paper measures at {f}", p.id);
        }
        feed_only += feeds.len();
        fewer += usize::from(arm.eval_times_h.len() - arm.scored_unmeasured < paper_arm.eval_times_h.len());
    }
    assert!(feed_only >= 4, "the cohort has nutrition changes between checks ({feed_only})");
    assert!(fewer >= 2, "fewer BG checks without them ({fewer} patients)");
}

/// Without a BG at a nutrition change, a decision there is made on a reading the chart has
/// acted on already: where the chart's advice on that window gives dextrose, none is given
/// again, and where the model gives no advice the rate in force runs on.
#[test]
fn without_bg_at_feed_changes_an_old_reading_gets_no_second_dextrose_and_a_fallback_keeps_the_rate() {
    let cohort = generate(CohortSettings {
        patients: 200,
        groups: 20,
        seed: 3,
        meter_cv: 0.05,
        si_drift: 0.3,
        counter_regulation_per_min: 0.0,
    });
    let charts = Charts::shipped();
    let settings = [AdviceSettings::default()];
    let (mut old_dextrose, mut fallbacks) = (0, 0);
    for chart_id in ["A", "B"] {
        let chart = charts.get(chart_id).unwrap();
        for p in &cohort.patients {
            let schedule = &cohort.schedules[p.group];
            let forecast =
                Measurement { bg_at_feed_changes: false, keep_windows: true, ..Measurement::with_noise(0.05) };
            let o = run_patient(p, schedule, chart, &settings, forecast).unwrap();
            let arm = &o.controller_arms[0].arm;
            for (k, (w, i)) in arm.windows.iter().zip(&arm.interventions).enumerate() {
                // A decision whose window's last BG is older than the decision: a nutrition
                // change decided from the forecast.
                let latest = w.data.glucose.last().unwrap().t_h;
                if latest > -1e-9 {
                    continue;
                }
                let chart_advice = glycemic_cds::advice::decide(w, chart, &settings[0]).unwrap().chart;
                if chart_advice.dextrose_g.is_some() {
                    old_dextrose += 1;
                    assert_eq!(i.dextrose_g, None, "patient {} at {}: dextrose again on an old reading", p.id, i.t_h);
                }
                if i.fallback {
                    fallbacks += 1;
                    let before = if k == 0 { None } else { Some(arm.interventions[k - 1].rate_u_per_h) };
                    assert!(
                        before.is_none_or(|r| (r - i.rate_u_per_h).abs() < 1e-9),
                        "patient {} at {}: a fallback on an old reading changed the rate",
                        p.id,
                        i.t_h
                    );
                }
            }
        }
    }
    println!(
        "decisions on an old reading where the chart would give dextrose: {old_dextrose}; fallbacks there: {fallbacks}"
    );
    assert!(old_dextrose >= 1, "the cohort has a decision on an old low reading");
    assert!(fallbacks >= 1, "the cohort has a fallback on an old reading");
}
