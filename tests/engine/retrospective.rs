//! The retrospective evaluation end to end: the synthetic ward generator, the loader and the
//! `evaluate` command on the shipped example.

use std::process::Command;

use glycemic_cds::evaluation::retrospective::{events, read_csv};
use glycemic_cds::protocol::Charts;
use glycemic_cds::sim::ward;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
}

#[test]
fn the_shipped_example_is_the_generator_s_output_and_loads_without_refusals() {
    let path = format!("{}/examples/synthetic-ward-30.csv", env!("CARGO_MANIFEST_DIR"));
    let shipped = std::fs::read(&path).unwrap();
    let mut again = Vec::new();
    ward::write_csv(&ward::ward(30, 1, &Charts::shipped()), &mut again).unwrap();
    assert!(shipped == again, "examples/synthetic-ward-30.csv is what `cohort --patients 30 --seed 1` writes");
    let loaded = read_csv(shipped.as_slice(), |_| {}).unwrap();
    assert!(loaded.rejected.is_empty(), "{:?}", loaded.rejected);
    assert_eq!(loaded.patients.len(), 30);
    assert!(loaded.patients.iter().all(|p| p.patient_id.starts_with("synthetic-")));
    let n_events: usize = loaded.patients.iter().map(|p| events(p).len()).sum();
    assert!(n_events > 10, "the lapses make adverse events happen ({n_events})");
    let mmol = String::from_utf8_lossy(&shipped).matches("mmol/L").count();
    assert!(mmol > 0, "some patients are recorded in mmol/L");
}

#[test]
fn evaluate_on_the_shipped_example_writes_the_tables() {
    let out = std::env::temp_dir().join(format!("gcds-eval-{}", std::process::id()));
    let data = format!("{}/examples/synthetic-ward-30.csv", env!("CARGO_MANIFEST_DIR"));
    let run = bin().args(["evaluate", "--data", &data, "--out"]).arg(&out).output().unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let text = String::from_utf8_lossy(&run.stdout);
    assert!(text.contains("| LQG more appropriate than protocol |"), "{text}");
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["cohort"]["patients"], 30);
    assert_eq!(summary["rejected_rows"], 0);
    let counts = summary["counts"].as_array().unwrap();
    assert_eq!(counts.len(), 4, "A and B, hypo and hyper");
    for c in counts {
        let sum: u64 = c["outcomes"].as_object().unwrap().values().map(|v| v.as_u64().unwrap()).sum();
        assert_eq!(sum, c["events"].as_u64().unwrap(), "every judged event has one outcome");
    }
    let counts_csv = std::fs::read_to_string(out.join("counts.csv")).unwrap();
    assert!(
        counts_csv.starts_with("protocol,event_type,outcome,events")
            && counts_csv.contains("A,hyperglycaemia,lqg_more_appropriate,")
    );
    let cohort_csv = std::fs::read_to_string(out.join("cohort.csv")).unwrap();
    assert!(cohort_csv.contains("bg_measurements,") && cohort_csv.contains("patients,30"));
    let events = std::fs::read_to_string(out.join("events.csv")).unwrap();
    let header = events.lines().next().unwrap();
    assert!(header.contains("i_real_u_per_h") && header.contains("i_lqg_u_per_h") && header.contains("outcome"));
    let judged = summary["cohort"]["hypoglycaemic_events"].as_u64().unwrap()
        + summary["cohort"]["hyperglycaemic_events"].as_u64().unwrap();
    assert_eq!(events.lines().count() as u64 - 1, 2 * judged, "one row per event and chart");
    std::fs::remove_dir_all(out).ok();
}

#[test]
fn a_file_with_bad_rows_is_evaluated_with_the_rows_reported() {
    let dir = std::env::temp_dir().join(format!("gcds-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("data.csv");
    std::fs::write(&data, "patient_id,time,kind,value,unit,carbs_g_per_l\np,2019-03-02T14:05:00-07:00,bg,150,mg/dL,\np,2019-03-02T15:05:00,bg,150,mg/dL,\n").unwrap();
    let run = bin().args(["evaluate", "--data"]).arg(&data).arg("--out").arg(dir.join("out")).output().unwrap();
    // The rest is evaluated, and the exit code says that rows were refused (as `recommend`'s).
    assert_eq!(run.status.code(), Some(1));
    let rejected = std::fs::read_to_string(dir.join("out/rejected.csv")).unwrap();
    assert!(rejected.contains("3,") && rejected.contains("bad time"), "{rejected}");
    std::fs::remove_dir_all(dir).ok();
}
