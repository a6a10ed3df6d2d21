//! Criterion benchmarks of the engine on the shipped example windows.
//!
//! - `fit/*`: the MSG fit alone on a validated window;
//! - `recommend/*`: fit + chart + LQG + forecasts, from a validated window to the recommendation;
//! - `end_to_end/*`: JSON bytes in, JSON bytes out (parse, validate, recommend, serialise).
//!
//! `typical` is `examples/window-typical.json` (19 BG values, 6 insulin and 3 feed changes in
//! the 24 h); `dense` is `examples/window-dense.json` (288 BG values, 5-minute CGM).
//! Run: `cargo bench --bench engine`.

use criterion::{Criterion, criterion_group, criterion_main};
use glycemic_cds::advice::{self, AdviceSettings};
use glycemic_cds::model::{self, EventGrid, FitSettings};
use glycemic_cds::protocol::Charts;
use glycemic_cds::window::Window;
use std::hint::black_box;

fn read(name: &str) -> Vec<u8> {
    std::fs::read(format!("{}/examples/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn benches(c: &mut Criterion) {
    let charts = Charts::shipped();
    let settings = AdviceSettings::default();
    for (label, file) in [("typical", "window-typical.json"), ("dense", "window-dense.json")] {
        let bytes = read(file);
        let window = Window::from_json(&bytes, &charts).unwrap();
        c.bench_function(&format!("fit/{label}"), |b| {
            b.iter(|| model::fit(&EventGrid::new(black_box(&window.data)), &FitSettings::default()).unwrap())
        });
        c.bench_function(&format!("recommend/{label}"), |b| {
            b.iter(|| advice::recommend(black_box(&window), &charts, &settings).unwrap())
        });
        c.bench_function(&format!("end_to_end/{label}"), |b| {
            b.iter(|| {
                let w = Window::from_json(black_box(&bytes), &charts).unwrap();
                serde_json::to_vec(&advice::recommend(&w, &charts, &settings).unwrap()).unwrap()
            })
        });
    }
}

criterion_group!(engine, benches);
criterion_main!(engine);
