//! `glycemic-cds recommend`: windows in (one JSON document, or JSON Lines), one recommendation
//! per window out, as JSON Lines. No server, no database.
//!
//! If the whole input is one JSON value it is one window (pretty-printed is fine); otherwise
//! every non-empty line is a window. A window that is refused gives its problem document on its
//! line, with `"line"` added, and the others go on. Windows are processed in parallel (rayon)
//! in chunks, and written in input order.

use std::io::{BufRead, Write};

use rayon::prelude::*;
use serde::Serialize;

use crate::advice::{self, AdviceSettings};
use crate::problem::Problem;
use crate::protocol::Charts;
use crate::window::Window;

/// Lines handed to the thread pool at a time: bounds memory on large inputs.
const CHUNK_LINES: usize = 4096;

/// How many windows were answered and how many refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Summary {
    /// Windows with a recommendation.
    pub ok: usize,
    /// Windows refused.
    pub failed: usize,
}

#[derive(Serialize)]
struct LineProblem<'a> {
    line: usize,
    #[serde(flatten)]
    problem: &'a Problem,
}

/// One window's output line (without the newline).
pub fn recommend_one(bytes: &[u8], line: usize, charts: &Charts, settings: &AdviceSettings) -> (String, bool) {
    let result = match Window::from_json(bytes, charts) {
        Err(e) => Err(Problem::from(&e)),
        Ok(w) => advice::recommend(&w, charts, settings)
            .map_err(|e| Problem::new(500, "engine_error", "The engine could not advise", e.to_string())),
    };
    match result {
        Ok(rec) => (serde_json::to_string(&rec).unwrap_or_default(), true),
        Err(problem) => (serde_json::to_string(&LineProblem { line, problem: &problem }).unwrap_or_default(), false),
    }
}

/// Reads windows from `input` and writes recommendations to `output`.
pub fn run(
    mut input: impl BufRead,
    mut output: impl Write,
    charts: &Charts,
    settings: &AdviceSettings,
) -> std::io::Result<Summary> {
    let mut all = Vec::new();
    input.read_to_end(&mut all)?;
    let mut summary = Summary::default();
    let single = serde_json::from_slice::<serde::de::IgnoredAny>(&all).is_ok();
    let lines: Vec<(usize, &[u8])> = if single {
        vec![(1, all.as_slice())]
    } else {
        all.split(|&b| b == b'\n')
            .enumerate()
            .map(|(k, l)| (k + 1, l.strip_suffix(b"\r").unwrap_or(l)))
            .filter(|(_, l)| !l.iter().all(u8::is_ascii_whitespace))
            .collect()
    };
    for chunk in lines.chunks(CHUNK_LINES) {
        let results: Vec<(String, bool)> =
            chunk.par_iter().map(|&(line, bytes)| recommend_one(bytes, line, charts, settings)).collect();
        for (text, ok) in results {
            output.write_all(text.as_bytes())?;
            output.write_all(b"\n")?;
            if ok {
                summary.ok += 1;
            } else {
                summary.failed += 1;
            }
        }
    }
    output.flush()?;
    Ok(summary)
}
