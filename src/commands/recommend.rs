//! `glycemic-cds recommend`: windows in, one recommendation per window out, as JSON Lines. No
//! server, no database: each window takes the application layer's one path,
//! [`service::advise`], exactly as a posted window does, clock check included.
//!
//! The input is read as a stream, so memory stays bounded on any file size:
//! - if its first non-blank line is a whole JSON value, the input is JSON Lines and every
//!   non-blank line is a window; a line that is not JSON gets its problem (with a hint) and the
//!   others go on;
//! - otherwise it is one or more JSON documents, pretty-printed or not, one after another; a
//!   syntax error ends the input there, since no later document can be found reliably.
//!
//! Windows are advised in parallel (rayon) in chunks and written in input order. A refused
//! window gives its problem document on its line, with `"line"` (or `"document"`) added.
//!
//! With a [`BundleContext`] (`--decision-time` and `--protocol`), every document is a FHIR R4
//! Bundle, read into the window as `POST /v1/recommendations` reads `application/fhir+json`.

use std::io::{BufRead, Read, Write};

use rayon::prelude::*;
use serde::Serialize;
use time::OffsetDateTime;

use crate::fhir::BundleContext;
use crate::problem::Problem;
use crate::service::{self, Engine, ServiceError, WindowInput};

/// Windows handed to the thread pool at a time: with the streaming reader, this bounds memory.
const CHUNK: usize = 1024;

/// Said with every line that is not JSON in JSON Lines input.
const LINES_HINT: &str = "in JSON Lines input each line must hold one whole window; for pretty-printed windows, start the input with one (the input is then read as JSON documents one after another)";

/// Said when a JSON document cannot be read.
const DOCUMENT_HINT: &str =
    "the input is read as JSON documents one after another; this one is not valid JSON, so reading stopped here";

/// How many windows were answered and how many refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Summary {
    /// Windows with a recommendation.
    pub ok: usize,
    /// Windows refused.
    pub failed: usize,
}

/// Why `recommend` could not run at all.
#[derive(Debug, thiserror::Error)]
pub enum RecommendError {
    /// Reading or writing failed.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// Nothing to advise on.
    #[error("no window in the input: give one JSON window, several one after another, or JSON Lines")]
    Empty,
}

/// Where a window was in the input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
enum Place {
    /// Line number (JSON Lines).
    Line(usize),
    /// Document number (JSON documents).
    Document(usize),
}

#[derive(Serialize)]
struct PlacedProblem<'a> {
    #[serde(flatten)]
    place: Place,
    #[serde(flatten)]
    problem: &'a Problem,
    #[serde(skip_serializing_if = "Option::is_none")]
    hint: Option<&'static str>,
}

fn problem_of(e: &ServiceError) -> Problem {
    match e {
        ServiceError::Window(w) => Problem::from(w),
        other => Problem::new(500, "engine_error", "The engine could not advise", other.to_string()),
    }
}

/// One window's output line (without the newline) and whether it was advised.
fn recommend_one(
    bytes: &[u8],
    place: Place,
    engine: &Engine,
    now: Option<OffsetDateTime>,
    bundle: Option<&BundleContext>,
) -> (String, bool) {
    let advised = match bundle {
        None => service::advise(engine, bytes, now),
        Some(context) => {
            let input = WindowInput::Fhir { bundle: bytes.to_vec(), context: context.clone() };
            service::advise_input(engine, input, now).map(|(a, _)| a)
        }
    };
    match advised {
        Ok(a) => (serde_json::to_string(&a.recommendation).unwrap_or_default(), true),
        Err(e) => {
            let problem = problem_of(&e);
            let hint = matches!(e, ServiceError::Window(crate::window::WindowError::Malformed(_)))
                .then_some(LINES_HINT)
                .filter(|_| matches!(place, Place::Line(_)));
            (serde_json::to_string(&PlacedProblem { place, problem: &problem, hint }).unwrap_or_default(), false)
        }
    }
}

/// Advises a chunk in parallel and writes it in order.
fn flush(
    chunk: &mut Vec<(Place, Vec<u8>)>,
    output: &mut impl Write,
    engine: &Engine,
    now: Option<OffsetDateTime>,
    bundle: Option<&BundleContext>,
    summary: &mut Summary,
) -> std::io::Result<()> {
    let results: Vec<(String, bool)> =
        chunk.par_iter().map(|(place, bytes)| recommend_one(bytes, *place, engine, now, bundle)).collect();
    for (text, ok) in results {
        output.write_all(text.as_bytes())?;
        output.write_all(b"\n")?;
        if ok {
            summary.ok += 1;
        } else {
            summary.failed += 1;
        }
    }
    chunk.clear();
    Ok(())
}

fn blank(line: &[u8]) -> bool {
    line.iter().all(u8::is_ascii_whitespace)
}

fn trim_newline(mut line: &[u8]) -> &[u8] {
    line = line.strip_suffix(b"\n").unwrap_or(line);
    line.strip_suffix(b"\r").unwrap_or(line)
}

/// Reads windows from `input` and writes recommendations to `output`. `now` is the clock the
/// decision times are checked against (`None`: no check); with `bundle`, every document is read
/// as a FHIR Bundle.
pub fn run(
    mut input: impl BufRead,
    mut output: impl Write,
    engine: &Engine,
    now: Option<OffsetDateTime>,
    bundle: Option<&BundleContext>,
) -> Result<Summary, RecommendError> {
    let mut summary = Summary::default();
    let mut line = Vec::new();
    let mut number = 0;
    // The first non-blank line decides the form.
    loop {
        line.clear();
        if input.read_until(b'\n', &mut line)? == 0 {
            return Err(RecommendError::Empty);
        }
        number += 1;
        if !blank(&line) {
            break;
        }
    }
    let mut chunk = Vec::with_capacity(CHUNK);
    if serde_json::from_slice::<serde::de::IgnoredAny>(trim_newline(&line)).is_ok() {
        chunk.push((Place::Line(number), trim_newline(&line).to_vec()));
        loop {
            line.clear();
            if input.read_until(b'\n', &mut line)? == 0 {
                break;
            }
            number += 1;
            if blank(&line) {
                continue;
            }
            chunk.push((Place::Line(number), trim_newline(&line).to_vec()));
            if chunk.len() == CHUNK {
                flush(&mut chunk, &mut output, engine, now, bundle, &mut summary)?;
            }
        }
    } else {
        let stream = std::io::Cursor::new(std::mem::take(&mut line)).chain(input);
        let documents = serde_json::Deserializer::from_reader(stream).into_iter::<serde_json::Value>();
        for (k, doc) in documents.enumerate() {
            let place = Place::Document(k + 1);
            match doc {
                Ok(value) => chunk.push((place, serde_json::to_vec(&value).unwrap_or_default())),
                Err(e) if e.is_io() => return Err(RecommendError::Io(e.into())),
                Err(e) => {
                    flush(&mut chunk, &mut output, engine, now, bundle, &mut summary)?;
                    let problem = Problem::new(400, "malformed_json", "The body is not valid JSON", e.to_string());
                    let text =
                        serde_json::to_string(&PlacedProblem { place, problem: &problem, hint: Some(DOCUMENT_HINT) })
                            .unwrap_or_default();
                    output.write_all(text.as_bytes())?;
                    output.write_all(b"\n")?;
                    summary.failed += 1;
                    break;
                }
            }
            if chunk.len() == CHUNK {
                flush(&mut chunk, &mut output, engine, now, bundle, &mut summary)?;
            }
        }
    }
    flush(&mut chunk, &mut output, engine, now, bundle, &mut summary)?;
    output.flush()?;
    Ok(summary)
}
