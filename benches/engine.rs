//! Criterion benchmarks of the engine on the shipped example windows.
//!
//! - `fit/*`: the MSG fit alone on a validated window (maximum likelihood);
//! - `fit_map/*`: the same fit with the ward's prior of `examples/prior-ward.json` (maximum a
//!   posteriori, with the posterior's standard error of ln beta);
//! - `recommend/*`: fit + chart + controller + forecasts, from a validated window to the wire
//!   recommendation (rounded, absolute times);
//! - `end_to_end/*`: JSON bytes in, JSON bytes out through the application layer's one path
//!   (`service::advise`: parse, validate, decide, build) and serialisation;
//! - `chance/*`: one `P(BG < 70 at 2 h)` of the MAP fit, over the whole posterior
//!   (`control::JointOutlook`, R8; `placed`: another rate once its points are placed) and over
//!   ln beta alone (`control::Outlook`, Revision 2).
//!
//! `typical` is `examples/window-typical.json` (19 BG values, 6 insulin and 3 feed changes in
//! the 24 h); `dense` is `examples/window-dense.json` (288 BG values, 5-minute CGM).
//! Run: `cargo bench --bench engine`.

use criterion::{Criterion, criterion_group, criterion_main};
use glycemic_cds::advice::{self, AdviceSettings};
use glycemic_cds::control::{JointOutlook, Outlook, RiskSettings, Side};
use glycemic_cds::model::{self, EventGrid, FitSettings};
use glycemic_cds::protocol::Charts;
use glycemic_cds::service::{self, Engine};
use glycemic_cds::window::Window;
use glycemic_cds::wire::Recommendation;
use std::hint::black_box;

fn read(name: &str) -> Vec<u8> {
    std::fs::read(format!("{}/examples/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn benches(c: &mut Criterion) {
    let charts = Charts::shipped();
    let settings = AdviceSettings::default();
    let engine = Engine::new(charts.clone(), settings);
    let (_, prior) = model::PriorFile::parse(&read("prior-ward.json")).unwrap();
    for (label, file) in [("typical", "window-typical.json"), ("dense", "window-dense.json")] {
        let bytes = read(file);
        let window = Window::from_json(&bytes, &charts).unwrap();
        let chart = charts.get(&window.protocol_id).unwrap();
        c.bench_function(&format!("fit/{label}"), |b| {
            b.iter(|| model::fit(&EventGrid::new(black_box(&window.data)), &FitSettings::default()).unwrap())
        });
        let map = FitSettings { prior: Some(prior), ..FitSettings::default() };
        c.bench_function(&format!("fit_map/{label}"), |b| {
            b.iter(|| model::fit(&EventGrid::new(black_box(&window.data)), &map).unwrap())
        });
        c.bench_function(&format!("recommend/{label}"), |b| {
            b.iter(|| {
                let a = advice::advise(black_box(&window), chart, &settings).unwrap();
                Recommendation::new(&window, chart, &a, &settings, &Default::default())
            })
        });
        let fitted = model::fit(&EventGrid::new(&window.data), &map).unwrap();
        let grid = EventGrid::new(&window.data);
        let covariance = model::posterior_covariance(&grid, &fitted.params, Some(&prior)).unwrap();
        let last = window.data.glucose.last().unwrap();
        let start = model::StateEstimate { mean_mg_dl: last.glucose_mg_dl, var_mg2_dl2: 4.0 };
        let d = window.data.nutrition_mg_dl_per_h.value_at(last.t_h);
        let u = window.data.insulin_u_per_h.value_at(last.t_h) + 1.0;
        let risk = RiskSettings::default();
        let joint = JointOutlook {
            params: fitted.params,
            start,
            nutrition_mg_dl_per_h: d,
            covariance,
            omega2: risk.omega_per_sqrt_h * risk.omega_per_sqrt_h,
            effective_age_h: risk.effective_age_h,
            nested: None,
            temper: 1.0,
        };
        c.bench_function(&format!("chance/joint/{label}"), |b| b.iter(|| black_box(&joint).p_below(2.0, u, 70.0)));
        let nested = JointOutlook {
            nested: model::nested_posterior(&grid, &fitted.params, Some(&prior), &covariance).map(std::sync::Arc::new),
            ..joint.clone()
        };
        c.bench_function(&format!("chance/nested/{label}"), |b| b.iter(|| black_box(&nested).p_below(2.0, u, 70.0)));
        c.bench_function(&format!("nested_posterior/{label}"), |b| {
            b.iter(|| model::nested_posterior(&grid, black_box(&fitted.params), Some(&prior), &covariance))
        });
        let placed = joint.placed(2.0, u, 70.0, Side::Below);
        c.bench_function(&format!("chance/placed/{label}"), |b| b.iter(|| black_box(&placed).p_below(u + 0.5)));
        let beta_only = Outlook::new(fitted.params, start, d, covariance[(2, 2)].sqrt(), None, false, &risk);
        c.bench_function(&format!("chance/beta_only/{label}"), |b| {
            b.iter(|| black_box(&beta_only).p_below(2.0, u, 70.0))
        });
        c.bench_function(&format!("end_to_end/{label}"), |b| {
            b.iter(|| {
                let a = service::advise(&engine, black_box(&bytes), None).unwrap();
                serde_json::to_vec(&a.recommendation).unwrap()
            })
        });
    }
}

criterion_group!(engine, benches);
criterion_main!(engine);
