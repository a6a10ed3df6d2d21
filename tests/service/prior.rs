//! The ward's prior learned from the audit log equals the one learned from the cohort file the
//! windows came from, on both backends: the service stores what the `prior` rule reads.

use axum::http::StatusCode;
use glycemic_cds::advice::AdviceSettings;
use glycemic_cds::commands;
use glycemic_cds::protocol::Charts;
use glycemic_cds::service::Engine;
use glycemic_cds::service::prior::cohort_windows;

use glycemic_cds::api::ServiceConfig;
use glycemic_cds::model::PriorFile;
use glycemic_cds::store::ports::*;
use serde_json::Value;

use crate::common::app::{example, spawn_app, spawn_app_engine, temp_dir};
use crate::common::db::Backend;

async fn the_prior_from_the_audit_log_equals_the_prior_from_the_cohort_file(backend: Backend) {
    the_audit_logs_prior_is_the_cohort_files(backend, None).await;
}

/// A service under the shipped population prior (the default) stores fits made with it: `prior`
/// makes them again without, and learns the same ward's prior as from the cohort file.
async fn a_log_written_under_the_population_prior_teaches_the_same_prior(backend: Backend) {
    the_audit_logs_prior_is_the_cohort_files(backend, Some(glycemic_cds::advice::PriorInUse::population())).await;
}

async fn the_audit_logs_prior_is_the_cohort_files(
    backend: Backend,
    served_with: Option<glycemic_cds::advice::PriorInUse>,
) {
    let served = Engine::new(Charts::shipped(), AdviceSettings::default());
    let served = match &served_with {
        Some(p) => served.with_prior_in_use(p),
        None => served,
    };
    assert_eq!(served.settings.fit.prior.is_some(), served_with.is_some());
    let app = spawn_app_engine(backend, ServiceConfig::default(), None, served).await;
    let dir = temp_dir("prior");
    let path = dir.0.join("ward.csv");
    commands::cohort::run(12, 21, &path, &Charts::shipped()).unwrap();
    let engine = Engine::new(Charts::shipped(), AdviceSettings::default());
    let (from_file, rejected) = commands::prior::cohort_samples(&path, &engine, "A").unwrap();
    assert_eq!(rejected, 0);

    // The same windows, posted to the service as an integration would.
    let loaded = commands::evaluate::load(&path).unwrap();
    let mut posted = 0;
    for p in &loaded.patients {
        for w in cohort_windows(p, "A") {
            let r = app.post_window(&serde_json::to_value(&w).unwrap()).await;
            assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
            assert_eq!(r.json["model"].get("prior").is_some(), served_with.is_some(), "{}", r.text);
            posted += 1;
        }
    }
    let from_audit = commands::prior::audit_samples(&app.db.url, &engine).await.unwrap();
    assert_eq!(from_audit.recommendations, posted);
    assert_eq!(from_audit.refitted, if served_with.is_some() { posted } else { 0 });
    assert_eq!(from_file.recommendations, posted);
    assert_eq!(from_audit.samples.len(), from_file.samples.len());
    assert!(from_file.samples.len() > 50, "{} fits qualify", from_file.samples.len());

    let now = time::OffsetDateTime::now_utc();
    let a = from_audit.learn("audit log", now, 1).unwrap();
    let b = from_file.learn("cohort file", now, 1).unwrap();
    assert_eq!((a.provenance.patients, a.provenance.fits), (b.provenance.patients, b.provenance.fits));
    assert_eq!(a.provenance.patients, 12);
    for i in 0..4 {
        assert!((a.mean[i] - b.mean[i]).abs() <= 1e-9, "mean {i}: {} vs {}", a.mean[i], b.mean[i]);
        for j in 0..4 {
            let (x, y) = (a.covariance[i][j], b.covariance[i][j]);
            assert!((x - y).abs() <= 1e-9, "covariance {i},{j}: {x} vs {y}");
        }
    }
}

/// A prior learned from a small synthetic ward, through its file.
fn ward_prior() -> (glycemic_cds::model::Prior, glycemic_cds::model::PriorProvenance) {
    let dir = temp_dir("ward-prior");
    let path = dir.0.join("ward.csv");
    commands::cohort::run(12, 22, &path, &Charts::shipped()).unwrap();
    let engine = Engine::new(Charts::shipped(), AdviceSettings::default());
    let (samples, _) = commands::prior::cohort_samples(&path, &engine, "A").unwrap();
    let file = samples.learn("cohort file ward.csv", time::OffsetDateTime::now_utc(), 1).unwrap();
    let (file, prior) = PriorFile::parse(&serde_json::to_vec(&file).unwrap()).unwrap();
    (prior, file.provenance)
}

/// The typical example cut to its last five hours of BG (six values).
fn five_hour_window() -> Value {
    let mut w = example("window-typical.json");
    let decision = time::OffsetDateTime::parse(
        w["decision_time"].as_str().unwrap(),
        &time::format_description::well_known::Rfc3339,
    )
    .unwrap();
    let glucose: Vec<Value> = w["glucose"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|g| {
            let t = time::OffsetDateTime::parse(
                g["time"].as_str().unwrap(),
                &time::format_description::well_known::Rfc3339,
            )
            .unwrap();
            decision - t <= time::Duration::hours(5)
        })
        .cloned()
        .collect();
    assert!(glucose.len() >= 3);
    w["glucose"] = Value::Array(glucose);
    w
}

async fn with_a_prior_a_five_hour_window_is_advised_and_the_record_names_the_prior(backend: Backend) {
    let window = five_hour_window();
    // Without a prior: too little data.
    let plain = spawn_app(backend).await;
    let r = plain.post_window(&window).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.json["lqg"]["reason"], "too_little_data", "{}", r.text);
    assert!(r.json["model"].get("prior").is_none());
    // Nor under the shipped population prior, the default: it was not learned on this ward, so
    // it changes the fit and not the envelope.
    let population = Engine::new(Charts::shipped(), AdviceSettings::default())
        .with_prior_in_use(&glycemic_cds::advice::PriorInUse::population());
    let default = spawn_app_engine(backend, ServiceConfig::default(), None, population).await;
    let r = default.post_window(&window).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.json["lqg"]["reason"], "too_little_data", "{}", r.text);

    let (prior, provenance) = ward_prior();
    let engine = Engine::new(Charts::shipped(), AdviceSettings::default()).with_prior(prior, provenance.clone());
    let app = spawn_app_engine(backend, ServiceConfig::default(), None, engine).await;
    let r = app.post_window(&window).await;
    assert_eq!(r.status, StatusCode::CREATED, "{}", r.text);
    assert_eq!(r.json["lqg"]["status"], "available", "{}", r.text);
    let share = r.json["model"]["prior"]["share_of_ln_beta_information"].as_f64().unwrap();
    assert!(share > 0.0 && share < 1.0, "share {share}");
    let short = r.json["warnings"].as_array().unwrap().iter().find(|w| w["code"] == "short_window").unwrap();
    let said = format!("{:.0}%", 100.0 * share);
    assert!(short["message"].as_str().unwrap().contains(&said), "{short} should say {said}");

    // The audit record keeps where the prior came from.
    let stored = app.store.get(r.json["id"].as_str().unwrap()).await.unwrap().unwrap();
    let content: Value = serde_json::from_str(&stored.content).unwrap();
    let kept = &content["record"]["settings"]["prior_provenance"];
    assert_eq!(kept["source"], "cohort file ward.csv");
    assert_eq!(kept["patients"], provenance.patients);
    assert_eq!(kept["fits"], provenance.fits);
    assert!(content["record"]["settings"]["fit"]["prior"]["mean"].is_array(), "{}", content["record"]["settings"]);
}

on_both_backends! {
    the_prior_from_the_audit_log_equals_the_prior_from_the_cohort_file,
    a_log_written_under_the_population_prior_teaches_the_same_prior,
    with_a_prior_a_five_hour_window_is_advised_and_the_record_names_the_prior,
}
