//! Black-box tests of `glycemic-cds recommend`: the binary, its input forms and exit status.

use std::io::Write;
use std::process::{Command, Output, Stdio};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_glycemic-cds"))
}

fn example(name: &str) -> String {
    format!("{}/examples/{name}", env!("CARGO_MANIFEST_DIR"))
}

fn with_stdin(mut cmd: Command, input: &[u8]) -> Output {
    let mut child = cmd.stdin(Stdio::piped()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    child.stdin.take().unwrap().write_all(input).unwrap();
    child.wait_with_output().unwrap()
}

fn lines(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8(out.stdout.clone()).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn one_pretty_printed_window_gives_one_line_and_exit_0() {
    let out = bin().args(["recommend", "--input", &example("window-typical.json")]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let recs = lines(&out);
    assert_eq!(recs.len(), 1);
    assert_eq!(recs[0]["patient_id"], "example-typical-001");
    assert_eq!(recs[0]["lqg"]["status"], "available");
}

#[test]
fn json_lines_give_one_line_each_in_order_and_a_bad_window_fails_only_its_line() {
    let out = bin().args(["recommend", "-i", &example("windows.jsonl")]).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "one window is bad");
    let recs = lines(&out);
    assert_eq!(recs.len(), 4);
    let ids: Vec<_> = recs[..3].iter().map(|r| r["patient_id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["example-typical-001", "example-no-insulin-002", "example-low-003"]);
    let bad = &recs[3];
    assert_eq!(bad["line"], 4);
    assert_eq!(bad["status"], 422);
    assert_eq!(bad["code"], "invalid_window");
    let pointers: Vec<_> = bad["errors"].as_array().unwrap().iter().map(|e| e["pointer"].as_str().unwrap()).collect();
    assert!(pointers.contains(&"/decision_time") && pointers.contains(&"/glucose/3/unit"), "{pointers:?}");
}

#[test]
fn standard_input_works_and_malformed_lines_are_400_problems() {
    let good = std::fs::read_to_string(example("window-no-insulin.json")).unwrap().replace('\n', " ");
    let input = format!("{good}\n{{not json\n\n{good}\n");
    let mut cmd = bin();
    cmd.arg("recommend");
    let out = with_stdin(cmd, input.as_bytes());
    assert_eq!(out.status.code(), Some(1));
    let recs = lines(&out);
    assert_eq!(recs.len(), 3, "the blank line is skipped");
    assert_eq!(recs[1]["line"], 2);
    assert_eq!(recs[1]["status"], 400);
    assert_eq!(recs[2]["patient_id"], "example-no-insulin-002");
}

#[test]
fn no_patient_data_reaches_standard_error() {
    let out =
        bin().args(["recommend", "-i", &example("windows.jsonl")]).env("GLYCEMIC_CDS_LOG", "debug").output().unwrap();
    // The command ran and logged: a check of an empty log proves nothing.
    assert_eq!(out.status.code(), Some(1), "one window of four is refused");
    assert_eq!(lines(&out).len(), 4);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("recommend finished") && stderr.contains("\"ok\":3"), "{stderr}");
    for secret in ["example-typical-001", "example-low-003", "187"] {
        assert!(!stderr.contains(secret), "{secret} in logs: {stderr}");
    }
}

#[test]
fn a_broken_chart_file_stops_the_command_with_its_name_and_reason() {
    let dir = std::env::temp_dir().join(format!("gcds-charts-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("ward.toml"), "id = \"W\"\nname = \"x\"\n").unwrap();
    let out = bin()
        .args(["recommend", "-i", &example("window-typical.json"), "--protocols", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("ward.toml"), "{stderr}");
    assert!(out.stdout.is_empty());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn a_hospital_chart_from_a_directory_can_be_chosen_by_its_id() {
    let dir = std::env::temp_dir().join(format!("gcds-charts-ok-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let b = std::fs::read_to_string(format!("{}/protocols/B.toml", env!("CARGO_MANIFEST_DIR"))).unwrap();
    std::fs::write(dir.join("ward7.toml"), b.replacen("id = \"B\"", "id = \"ward-7\"", 1)).unwrap();
    let window = std::fs::read_to_string(example("window-typical.json"))
        .unwrap()
        .replace("\"protocol\": \"A\"", "\"protocol\": \"ward-7\"");
    let mut cmd = bin();
    cmd.args(["recommend", "--protocols", dir.to_str().unwrap()]);
    let out = with_stdin(cmd, window.as_bytes());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    assert_eq!(lines(&out)[0]["protocol"]["id"], "ward-7");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn concatenated_pretty_printed_windows_are_read_one_document_each() {
    let one = std::fs::read_to_string(example("window-typical.json")).unwrap();
    let two = std::fs::read_to_string(example("window-no-insulin.json")).unwrap();
    let mut cmd = bin();
    cmd.arg("recommend");
    let out = with_stdin(cmd, format!("{one}\n{two}\n").as_bytes());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stdout));
    let recs = lines(&out);
    let ids: Vec<_> = recs.iter().map(|r| r["patient_id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["example-typical-001", "example-no-insulin-002"]);
    // A broken document ends the input with one problem that says why, not hundreds.
    let mut cmd = bin();
    cmd.arg("recommend");
    let out = with_stdin(cmd, format!("{one}\n{{ \"patient_id\": \n{two}").as_bytes());
    assert_eq!(out.status.code(), Some(1));
    let recs = lines(&out);
    assert_eq!(recs.len(), 2, "{recs:?}");
    assert_eq!((recs[1]["document"].as_u64(), recs[1]["code"].as_str()), (Some(2), Some("malformed_json")));
    assert!(recs[1]["hint"].as_str().unwrap().contains("one after another"));
}

#[test]
fn a_malformed_json_line_carries_a_hint() {
    let good = std::fs::read_to_string(example("window-no-insulin.json")).unwrap().replace('\n', " ");
    let mut cmd = bin();
    cmd.arg("recommend");
    let out = with_stdin(cmd, format!("{good}\n{{\n").as_bytes());
    let recs = lines(&out);
    assert!(recs[1]["hint"].as_str().unwrap().contains("each line must hold one whole window"), "{recs:?}");
}

#[test]
fn empty_input_is_an_error_not_a_silent_success() {
    for input in ["", "\n \n"] {
        let mut cmd = bin();
        cmd.arg("recommend");
        let out = with_stdin(cmd, input.as_bytes());
        assert_eq!(out.status.code(), Some(2), "{input:?}");
        assert!(String::from_utf8_lossy(&out.stderr).contains("no window in the input"));
    }
}

fn temp(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("gcds-cli-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn evaluate_refuses_a_wrong_header_and_a_file_of_refused_rows_with_a_non_zero_exit() {
    let dir = temp("evaluate");
    let wrong = dir.join("wrong.csv");
    std::fs::write(&wrong, "patient,when,what,amount\np1,2026-03-01T00:00:00Z,bg,150\n").unwrap();
    let out = bin()
        .args(["evaluate", "--data", wrong.to_str().unwrap(), "--out", dir.join("o1").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("patient_id, time, kind, value, unit"), "{stderr}");
    let refused = dir.join("refused.csv");
    std::fs::write(
        &refused,
        "patient_id,time,kind,value,unit\np1,yesterday,bg,150,mg/dL\np1,2026-03-01T00:00:00Z,bg,150,mg/dl\n",
    )
    .unwrap();
    let out = bin()
        .args(["evaluate", "--data", refused.to_str().unwrap(), "--out", dir.join("o2").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("every one of the 2 data rows was refused"), "{stderr}");
    assert!(dir.join("o2/rejected.csv").exists());
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn evaluate_exits_1_when_it_refused_some_rows_and_takes_input_and_output_as_every_command_does() {
    let dir = temp("evaluate-partial");
    let data = dir.join("ward.csv");
    let mut text =
        std::fs::read_to_string(format!("{}/examples/synthetic-ward-30.csv", env!("CARGO_MANIFEST_DIR"))).unwrap();
    text.push_str("p1,yesterday,bg,150,mg/dL\n");
    std::fs::write(&data, text).unwrap();
    let out = bin()
        .args(["evaluate", "--input", data.to_str().unwrap(), "--output", dir.join("o").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 row(s) refused"));
    assert!(dir.join("o/summary.json").exists(), "the evaluation of the other rows stands");
    // The old spellings still work.
    let old = bin()
        .args(["evaluate", "--data", data.to_str().unwrap(), "--out", dir.join("o2").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(old.status.code(), Some(1));
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn simulate_takes_its_chart_directory_as_protocols_and_writes_its_table_and_progress_lines() {
    let dir = temp("simulate");
    let charts = dir.join("charts");
    std::fs::create_dir_all(&charts).unwrap();
    let b = std::fs::read_to_string(format!("{}/protocols/B.toml", env!("CARGO_MANIFEST_DIR"))).unwrap();
    std::fs::write(charts.join("w.toml"), b.replacen("id = \"B\"", "id = \"W\"", 1)).unwrap();
    let out = bin()
        .args([
            "simulate",
            "--patients",
            "4",
            "--groups",
            "2",
            "--charts",
            "W",
            "--protocols",
            charts.to_str().unwrap(),
        ])
        .args(["--out", dir.join("out").to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(dir.join("out/table.md").exists(), "simulate writes the table");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("patient-arms 4/4 done"), "progress lines when not on a terminal: {stderr}");
    std::fs::remove_dir_all(dir).ok();
}

#[test]
fn every_environment_variable_is_in_the_help() {
    let out = bin().arg("--help").output().unwrap();
    let help = String::from_utf8_lossy(&out.stdout);
    let src = std::fs::read_to_string(format!("{}/src/main.rs", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let mut names: Vec<&str> = src
        .match_indices("GLYCEMIC_CDS_")
        .map(|(k, _)| {
            let rest = &src[k..];
            &rest[..rest.find(|c: char| !(c.is_ascii_uppercase() || c == '_')).unwrap_or(rest.len())]
        })
        .collect();
    names.sort();
    names.dedup();
    assert!(names.len() >= 10, "{names:?}");
    let section = help.split("Environment variables").nth(1).expect("an environment section in --help");
    for n in names {
        // Once each, at the start of its line, with the commands that read it.
        let lines: Vec<&str> = section.lines().filter(|l| l.trim_start().starts_with(&format!("{n} "))).collect();
        assert_eq!(lines.len(), 1, "{n} in --help: {lines:?}");
        assert!(lines[0].trim_end().ends_with(')'), "{n} without its commands: {}", lines[0]);
    }
    // A variable shared by several commands names each of them.
    let threads = section.lines().find(|l| l.contains("GLYCEMIC_CDS_THREADS ")).unwrap();
    for command in ["evaluate", "simulate", "calibrate", "recommend"] {
        assert!(threads.contains(command), "{threads}");
    }
}

#[test]
fn a_risk_settings_file_changes_the_risk_figures_and_a_bad_one_stops_the_command_naming_the_field() {
    let dir = std::env::temp_dir().join(format!("glycemic-cds-risk-settings-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let window = std::fs::read(example("window-typical.json")).unwrap();
    let run = |settings: Option<&std::path::Path>| {
        let mut cmd = bin();
        cmd.arg("recommend");
        if let Some(s) = settings {
            cmd.arg("--risk-settings").arg(s);
        }
        with_stdin(cmd, &window)
    };
    let shipped = run(None);
    assert!(shipped.status.success(), "{}", String::from_utf8_lossy(&shipped.stderr));
    // The first build's wide spread: a valid file, a different advice or risk.
    let wide = run(Some(std::path::Path::new(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/docs/calibration/first-build-risk-settings.json"
    ))));
    assert!(wide.status.success(), "{}", String::from_utf8_lossy(&wide.stderr));
    let (a, b) = (&lines(&shipped)[0]["lqg"], &lines(&wide)[0]["lqg"]);
    assert_ne!((&a["rate_u_per_h"], &a["risk"]), (&b["rate_u_per_h"], &b["risk"]), "the file is in force");

    let bad = dir.join("bad.json");
    std::fs::write(
        &bad,
        br#"{"format": "glycemic-cds risk settings 1", "risk": {"omega_per_sqrt_h": -1},
            "provenance": {"source": "x", "pairs": 1, "patients": 1, "created": "2026-12-18T00:00:00Z", "engine_version": "x"}}"#,
    )
    .unwrap();
    let out = run(Some(&bad));
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.json") && err.contains("risk.omega_per_sqrt_h") && err.contains("outside"), "{err}");
    assert!(out.stdout.is_empty(), "nothing advised under a refused file");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A window with five hours of BG: too little data without a prior, advised with the ward's
/// prior (which the answer names); a broken prior file stops the command, naming the field.
#[test]
fn with_a_prior_file_a_five_hour_window_is_advised_and_a_bad_file_is_named() {
    let mut w: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(example("window-typical.json")).unwrap()).unwrap();
    let decision = w["decision_time"].as_str().unwrap().to_string();
    let parse = |s: &str| time::OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339).unwrap();
    let kept: Vec<serde_json::Value> = w["glucose"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|g| parse(&decision) - parse(g["time"].as_str().unwrap()) <= time::Duration::hours(5))
        .cloned()
        .collect();
    w["glucose"] = serde_json::Value::Array(kept);
    let input = w.to_string();
    let mut plain = bin();
    plain.arg("recommend");
    let out = with_stdin(plain, input.as_bytes());
    assert_eq!(lines(&out)[0]["lqg"]["reason"], "too_little_data");

    let mut with_prior = bin();
    with_prior.args(["recommend", "--prior", &example("prior-ward.json")]);
    let out = with_stdin(with_prior, input.as_bytes());
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rec = &lines(&out)[0];
    assert_eq!(rec["lqg"]["status"], "available", "{rec}");
    assert!(rec["model"]["prior"]["share_of_ln_beta_information"].as_f64().is_some_and(|s| s > 0.0 && s < 1.0));
    assert!(
        rec["warnings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|w| w["code"] == "short_window" && w["message"].as_str().unwrap().contains("the prior carried"))
    );

    let dir = std::env::temp_dir().join(format!("gcds-bad-prior-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("prior.json");
    let text =
        std::fs::read_to_string(example("prior-ward.json")).unwrap().replace("\"ln_sigma_mg_dl\"", "\"ln_sigma\"");
    std::fs::write(&bad, text).unwrap();
    let out = bin()
        .args(["recommend", "--prior", bad.to_str().unwrap(), "-i", &example("window-typical.json")])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("prior file") && err.contains("parameters"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// Without `--prior` the risk-bounded controller's fit is MAP under the shipped population
/// prior (spec R9), named in the answer; `--prior none` and `--controller paper` give the
/// paper's MLE, and an empty `--prior` is refused.
#[test]
fn the_shipped_population_prior_is_the_default_and_none_or_the_paper_controller_keep_the_mle() {
    let fit = |args: &[&str]| {
        let out = bin().args(["recommend", "-i", &example("window-typical.json")]).args(args).output().unwrap();
        assert!(out.status.success(), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
        lines(&out).remove(0)["model"].clone()
    };
    let default = fit(&[]);
    let none = fit(&["--prior", "none"]);
    let paper = fit(&["--controller", "paper"]);
    let share = default["prior"]["share_of_ln_beta_information"].as_f64().unwrap();
    assert!(share > 0.0 && share < 0.5, "the window's own data dominate: prior share {share}");
    assert!(none.get("prior").is_none() && paper.get("prior").is_none(), "{none} {paper}");
    assert_eq!(none["params"], paper["params"], "the paper's controller keeps the paper's fit");
    assert_ne!(default["params"], none["params"], "the prior moves the fit");
    let b = |m: &serde_json::Value| m["params"]["beta_mg_dl_per_u"].as_f64().unwrap();
    assert!((b(&default) / b(&none)).ln().abs() < 0.3, "a day of data decides beta: {} vs {}", b(&default), b(&none));

    let out = bin().args(["recommend", "--prior", "", "-i", &example("window-typical.json")]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("give a prior file, or none"));
}

/// `prior` refuses to overwrite its output and says why a cohort is too small to learn from.
#[test]
fn the_prior_command_writes_a_file_that_loads_and_refuses_a_cohort_too_small() {
    let dir = std::env::temp_dir().join(format!("gcds-prior-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out_file = dir.join("prior.json");
    let run = |cohort: &str| {
        bin().args(["prior", "--cohort", cohort, "--output", out_file.to_str().unwrap()]).output().unwrap()
    };
    let out = run(&example("synthetic-ward-30.csv"));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (file, _) = glycemic_cds::model::PriorFile::parse(&std::fs::read(&out_file).unwrap()).unwrap();
    assert_eq!(file.provenance.source, "cohort file synthetic-ward-30.csv");
    assert!(file.provenance.patients >= 25 && file.provenance.fits > file.provenance.patients);
    let again = run(&example("synthetic-ward-30.csv"));
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
    assert!(file.provenance.covariance_widened_by.is_none());

    // --widen multiplies the covariance and says so in the file.
    let wide_file = dir.join("wide.json");
    let out = bin()
        .args(["prior", "--cohort", &example("synthetic-ward-30.csv"), "--widen", "4"])
        .args(["--output", wide_file.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (wide, _) = glycemic_cds::model::PriorFile::parse(&std::fs::read(&wide_file).unwrap()).unwrap();
    assert_eq!(wide.provenance.covariance_widened_by, Some(4));
    assert!(wide.mean.iter().zip(file.mean).all(|(a, b)| (a - b).abs() <= 1e-12), "the same mean");
    for i in 0..4 {
        for j in 0..4 {
            assert!(
                (wide.covariance[i][j] - 4.0 * file.covariance[i][j]).abs()
                    <= 1e-12 * file.covariance[i][j].abs().max(1e-9)
            );
        }
    }

    // Five patients: too few to learn a covariance from.
    let csv = std::fs::read_to_string(example("synthetic-ward-30.csv")).unwrap();
    let mut lines = csv.lines();
    let header = lines.next().unwrap();
    let ids: std::collections::BTreeSet<&str> =
        csv.lines().skip(1).map(|l| l.split(',').next().unwrap()).take(2000).collect();
    let few: Vec<&str> = ids.into_iter().take(5).collect();
    let small: Vec<&str> =
        std::iter::once(header).chain(lines.filter(|l| few.contains(&l.split(',').next().unwrap()))).collect();
    let small_path = dir.join("small.csv");
    std::fs::write(&small_path, small.join("\n")).unwrap();
    std::fs::remove_file(&out_file).ok();
    let out = run(small_path.to_str().unwrap());
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("5 patients qualify") && err.contains("at least 10"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

/// `prior --database` reads an audit log; it never creates one.
#[test]
fn the_prior_command_refuses_an_audit_database_that_does_not_exist() {
    let dir = std::env::temp_dir().join(format!("gcds-prior-db-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let missing = dir.join("nothing-here.db");
    let out = bin()
        .args(["prior", "--database", &format!("sqlite://{}", missing.display())])
        .args(["--output", dir.join("prior.json").to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("does not exist"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!missing.exists(), "the file was created");
    std::fs::remove_dir_all(&dir).ok();
}

/// Every number and string of `shown` (the README's abridged JSON) equals the same path of
/// `got`; `"..."` and texts ending in `...` stand for what the README leaves out, and an array
/// shows its first elements.
fn shown_in(shown: &serde_json::Value, got: &serde_json::Value, at: &str, wrong: &mut Vec<String>) {
    use serde_json::Value;
    match (shown, got) {
        (Value::String(s), _) if s == "..." => {}
        (Value::String(s), Value::String(g)) if s.ends_with("...") => {
            if !g.starts_with(s.trim_end_matches("...").trim_end_matches("; ")) {
                wrong.push(format!("{at}: {s:?} is not how {g:?} begins"));
            }
        }
        (Value::Object(a), Value::Object(b)) => {
            for (k, v) in a {
                match b.get(k) {
                    Some(w) => shown_in(v, w, &format!("{at}.{k}"), wrong),
                    None => wrong.push(format!("{at}.{k}: not in the output")),
                }
            }
        }
        (Value::Array(a), Value::Array(b)) => {
            for (k, v) in a.iter().enumerate() {
                match b.get(k) {
                    Some(w) => shown_in(v, w, &format!("{at}[{k}]"), wrong),
                    None => wrong.push(format!("{at}[{k}]: not in the output")),
                }
            }
        }
        (Value::Number(a), Value::Number(b)) => {
            if (a.as_f64().unwrap() - b.as_f64().unwrap()).abs() > 1e-9 {
                wrong.push(format!("{at}: README {a}, binary {b}"));
            }
        }
        (a, b) if a == b => {}
        (a, b) => wrong.push(format!("{at}: README {a}, binary {b}")),
    }
}

/// `spec/clinical-safety.md` S11: the README's first example is what the binary prints.
#[test]
fn the_readmes_first_example_is_what_recommend_prints_for_it() {
    let readme = std::fs::read_to_string(format!("{}/README.md", env!("CARGO_MANIFEST_DIR"))).unwrap();
    let marker = "Output (abridged, from `examples/window-typical.json`, default controller):";
    let after = &readme[readme.find(marker).expect("the README's example") + marker.len()..];
    let block = after.split("```json").nth(1).unwrap().split("```").next().unwrap();
    let shown: serde_json::Value = serde_json::from_str(block).expect("the README's example is JSON");
    let out = bin().args(["recommend", "--input", &example("window-typical.json")]).output().unwrap();
    let got = &lines(&out)[0];
    let mut wrong = Vec::new();
    shown_in(&shown, got, "", &mut wrong);
    assert!(wrong.is_empty(), "the README's example differs from the binary's output:\n{}", wrong.join("\n"));
    // The prose after it names the same rates.
    let prose = after.split("```").nth(2).unwrap();
    for (what, v) in [("the model's", &got["lqg"]["rate_u_per_h"]), ("the chart's", &got["protocol"]["rate_u_per_h"])] {
        let rate = format!("{:.1} U/h", v.as_f64().unwrap());
        assert!(prose.contains(&rate), "the README's text does not give {what} {rate}");
    }
}
