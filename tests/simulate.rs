//! The in-silico trial end to end: a small trial through the library checks the invariants of
//! every arm; the binary gives byte-identical files for a seed whatever the thread count.

use std::process::Command;

use glycemic_cds::advice::AdviceSettings;
use glycemic_cds::evaluation::trial_summary::summarise;
use glycemic_cds::protocol::Charts;
use glycemic_cds::sim::cohort::{CohortSettings, WINDOW_H, generate};
use glycemic_cds::sim::trial::run_patient;

#[test]
fn a_small_trial_keeps_every_invariant() {
    let cohort = generate(CohortSettings { patients: 20, groups: 4, seed: 11, meter_cv: 0.05, si_drift: 0.3 });
    let charts = Charts::shipped();
    for id in ["A", "B"] {
        let chart = charts.get(id).unwrap();
        let outcomes: Vec<_> = cohort
            .patients
            .iter()
            .map(|p| run_patient(p, &cohort.schedules[p.group], chart, &AdviceSettings::default(), 0.05).unwrap())
            .collect();
        assert_eq!(outcomes.len(), 20);
        for o in &outcomes {
            for arm in [&o.protocol_arm, &o.lqg_arm] {
                assert!(!arm.eval_times_h.is_empty(), "patient {} has evaluations", o.id);
                assert_eq!(arm.eval_times_h.len(), arm.eval_bg_mg_dl.len());
                assert!(arm.eval_times_h.iter().all(|&t| t > WINDOW_H && t <= 2.0 * WINDOW_H + 1e-9), "inside the ETW");
                assert!(arm.eval_times_h.windows(2).all(|w| w[1] > w[0]));
                assert!(arm.interventions.iter().all(|i| i.t_h >= WINDOW_H - 1e-9 && i.t_h < 2.0 * WINDOW_H));
            }
            // The controller's own rates are capped; where it was unavailable the arm followed
            // the chart, whose rates are the chart's.
            for i in o.lqg_arm.interventions.iter().filter(|i| !i.fallback) {
                assert!((0.0..=25.0).contains(&i.rate_u_per_h), "LQG rate {} outside [0, 25]", i.rate_u_per_h);
            }
            // Both arms end at the same time; the LQG arm intervenes at least where the chart did.
            assert!(
                (o.protocol_arm.eval_times_h.last().unwrap() - o.lqg_arm.eval_times_h.last().unwrap()).abs() < 1e-9
            );
            assert!(o.lqg_arm.interventions.len() >= o.protocol_arm.interventions.len());
            let lqg_times: Vec<f64> = o.lqg_arm.interventions.iter().map(|i| i.t_h).collect();
            for i in &o.protocol_arm.interventions {
                assert!(lqg_times.iter().any(|t| (t - i.t_h).abs() < 1e-9), "protocol time {} in the LQG arm", i.t_h);
            }
        }
        let refs: Vec<_> = outcomes.iter().collect();
        let s = summarise(id, chart.target_mg_dl(), &refs);
        assert_eq!(s.patients, 20);
        assert!(s.minimum.ci95_low <= s.minimum.mean && s.minimum.mean <= s.minimum.ci95_high);
        let counted: usize = s.lqg_arm.mean.values().sum();
        assert_eq!(counted, 20, "every patient's mean is in one region");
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
    assert_eq!(rows, 1 + 24 * 2 * 2, "a row per patient, chart and arm");
    std::fs::remove_dir_all(base).ok();
}
