//! SVG figures with plotters: box plots over the region colours (the paper's Figure 3) and
//! example traces under each arm (its Figure S1). Deterministic output for a given input.
//!
//! Every legend sits in a strip of its own above the panels, so no key covers data; tick labels
//! are whole numbers; axis titles have room beside the tick labels.

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use crate::control::ControllerKind;
use crate::evaluation::regions::Region;
use crate::protocol::TargetRange;
use crate::sim::trial::{Arm, PatientOutcome};

/// Top of the BG axes (mg/dL).
const BG_TOP: f64 = 450.0;
/// Top of the insulin / feed axes (U/h, and mL/h divided by [`FEED_SCALE`]).
const RATE_TOP: f64 = 26.0;
/// Feed is drawn at this fraction of its rate so that it shares the insulin axis.
const FEED_SCALE: f64 = 0.1;
const FONT: &str = "sans-serif";
const GREY: RGBColor = RGBColor(110, 110, 110);

/// One arm of the trial as the figures draw it.
pub struct ArmStyle {
    /// Name in the legend and under the boxes.
    pub label: &'static str,
    /// Line and box colour.
    pub colour: RGBColor,
    /// Which arm: `None` for the chart's, else the controller's.
    pub controller: Option<ControllerKind>,
}

impl ArmStyle {
    /// This arm of a patient's outcome.
    pub fn of<'a>(&self, o: &'a PatientOutcome) -> Option<&'a Arm> {
        match self.controller {
            None => Some(&o.protocol_arm),
            Some(kind) => o.controller_arm(kind),
        }
    }
}

/// The arms of a trial: the chart alone, then each controller's.
pub fn trial_arms(controllers: &[ControllerKind]) -> Vec<ArmStyle> {
    let mut arms = vec![ArmStyle { label: "protocol", colour: RGBColor(31, 90, 200), controller: None }];
    for &kind in controllers {
        let (r, g, b) = kind.colour();
        arms.push(ArmStyle { label: kind.legend(), colour: RGBColor(r, g, b), controller: Some(kind) });
    }
    arms
}

/// The four colour bands: target, then mild, moderate and severe on both sides, with their
/// limits in words (the hypo and hyper sides of one level share a colour).
fn band_key(t: TargetRange) -> [(String, RGBColor); 4] {
    let c = |r| region_colour(r);
    [
        (format!("target {:.0}-{:.0}", t.low, t.high), c(Region::Target)),
        (format!("mild 70-{:.0} / {:.0}-250", t.low, t.high), c(Region::MildHypoglycaemia)),
        ("moderate 40-70 / 250-400".to_string(), c(Region::ModerateHypoglycaemia)),
        ("severe < 40 / > 400".to_string(), c(Region::SevereHypoglycaemia)),
    ]
}

fn region_colour(r: Region) -> RGBColor {
    match r {
        Region::SevereHypoglycaemia | Region::SevereHyperglycaemia => RGBColor(214, 39, 40),
        Region::ModerateHypoglycaemia | Region::ModerateHyperglycaemia => RGBColor(255, 127, 14),
        Region::MildHypoglycaemia | Region::MildHyperglycaemia => RGBColor(255, 221, 113),
        Region::Target => RGBColor(152, 223, 138),
    }
}

/// Quartiles by linear interpolation of the sorted values: (min, q1, median, q3, max).
pub fn five_numbers(values: &[f64]) -> Option<[f64; 5]> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let q = |p: f64| {
        let x = p * (v.len() - 1) as f64;
        let (lo, hi) = (x.floor() as usize, x.ceil() as usize);
        v[lo] + (v[hi] - v[lo]) * (x - lo as f64)
    };
    Some([v[0], q(0.25), q(0.5), q(0.75), v[v.len() - 1]])
}

type Error = Box<dyn std::error::Error>;
type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn bands<DB: DrawingBackend>(chart: &mut Chart<'_, DB>, x: (f64, f64), t: TargetRange) -> Result<(), Error>
where
    DB::ErrorType: 'static,
{
    for (k, r) in Region::ALL.iter().enumerate() {
        let lo = r.lower_mg_dl(t);
        let hi = Region::ALL.get(k + 1).map_or(BG_TOP, |n| n.lower_mg_dl(t)).min(BG_TOP);
        chart.draw_series(std::iter::once(Rectangle::new(
            [(x.0, lo), (x.1, hi)],
            region_colour(*r).mix(0.35).filled(),
        )))?;
    }
    Ok(())
}

/// What a legend entry shows before its text.
enum Swatch {
    Line(RGBColor),
    Band(RGBColor),
    /// Text only (a heading for the entries after it).
    Heading,
}

/// Width in pixels of `text` at `size`, as the SVG viewer will roughly draw it (plotters has no
/// font metrics without its font feature; sans-serif averages about 0.55 em per character).
fn text_width(text: &str, size: f64) -> i32 {
    (text.chars().count() as f64 * size * 0.55).ceil() as i32
}

/// One row of legend entries from the left edge of `area`, at height `y` (pixels).
fn legend_row<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    y: i32,
    items: &[(Swatch, String)],
) -> Result<(), Error>
where
    DB::ErrorType: 'static,
{
    const SIZE: f64 = 14.0;
    let mut x = 16;
    for (swatch, text) in items {
        match swatch {
            Swatch::Line(c) => area.draw(&PathElement::new(vec![(x, y + 7), (x + 22, y + 7)], c.stroke_width(3)))?,
            Swatch::Band(c) => {
                area.draw(&Rectangle::new([(x, y), (x + 22, y + 14)], c.mix(0.6).filled()))?;
                area.draw(&Rectangle::new([(x, y), (x + 22, y + 14)], GREY.stroke_width(1)))?;
            }
            Swatch::Heading => {}
        }
        let tx = if matches!(swatch, Swatch::Heading) { x } else { x + 28 };
        area.draw(&Text::new(text.clone(), (tx, y), (FONT, SIZE).into_font()))?;
        x = tx + text_width(text, SIZE * 0.81) + 24;
    }
    Ok(())
}

fn band_items(t: TargetRange) -> Vec<(Swatch, String)> {
    band_key(t).into_iter().map(|(text, c)| (Swatch::Band(c), text)).collect()
}

fn whole(v: &f64) -> String {
    format!("{v:.0}")
}

/// Box plots of per-patient minimum, maximum and mean BG, and of all BG values, per arm.
pub fn box_plots(
    outcomes: &[&PatientOutcome],
    arms: &[ArmStyle],
    t: TargetRange,
    title: &str,
) -> Result<String, Error> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1200, 560)).into_drawing_area();
        root.fill(&WHITE)?;
        let root = root.titled(title, (FONT, 20))?;
        let (key, body) = root.split_vertically(72);
        let mut first: Vec<(Swatch, String)> =
            arms.iter().map(|a| (Swatch::Line(a.colour), format!("{} arm", a.label))).collect();
        first.push((Swatch::Heading, "BG regions (mg/dL):".to_string()));
        first.extend(band_items(t));
        legend_row(&key, 6, &first)?;
        key.draw(&Text::new(
            "Box: 25th to 75th percentile; thick line: median; whiskers: lowest and highest value. \
             One value per patient (All BG: every evaluation reading).",
            (16, 34),
            (FONT, 14).into_font(),
        ))?;
        let panels = body.split_evenly((1, 4));
        let per_patient = |arm: &ArmStyle, pick: fn((f64, f64, f64)) -> f64| -> Vec<f64> {
            outcomes.iter().filter_map(|o| arm.of(o)?.min_max_mean().map(pick)).collect()
        };
        let every = |arm: &ArmStyle| -> Vec<f64> {
            outcomes.iter().filter_map(|o| arm.of(o)).flat_map(|a| a.eval_bg_mg_dl.iter().copied()).collect()
        };
        let data: [(&str, Vec<Vec<f64>>); 4] = [
            ("Minimum BG per patient", arms.iter().map(|a| per_patient(a, |m| m.0)).collect()),
            ("Maximum BG per patient", arms.iter().map(|a| per_patient(a, |m| m.1)).collect()),
            ("Mean BG per patient", arms.iter().map(|a| per_patient(a, |m| m.2)).collect()),
            ("All BG readings", arms.iter().map(every).collect()),
        ];
        let n = arms.len().max(1) as f64;
        for (panel, (name, values)) in panels.iter().zip(data) {
            let mut chart = ChartBuilder::on(panel)
                .caption(name, (FONT, 16))
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(64)
                .build_cartesian_2d(0.0..n, 0.0..BG_TOP)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .light_line_style(TRANSPARENT)
                .x_labels(2 * arms.len() + 1)
                .x_label_formatter(&|x: &f64| {
                    let k = x - 0.5;
                    let i = k.round();
                    if (k - i).abs() < 1e-9 && i >= 0.0 {
                        arms.get(i as usize).map_or(String::new(), |a| a.label.to_string())
                    } else {
                        String::new()
                    }
                })
                .y_label_formatter(&whole)
                .y_desc("BG (mg/dL)")
                .draw()?;
            bands(&mut chart, (0.0, n), t)?;
            for (k, (arm, values)) in arms.iter().zip(values).enumerate() {
                let Some([lo, q1, med, q3, hi]) = five_numbers(&values) else { continue };
                let c = k as f64 + 0.5;
                let w = 0.25;
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(c - w, q1), (c + w, q3)],
                    arm.colour.stroke_width(2),
                )))?;
                chart.draw_series(std::iter::once(PathElement::new(
                    vec![(c - w, med), (c + w, med)],
                    arm.colour.stroke_width(4),
                )))?;
                for (a, b) in [(q3, hi), (q1, lo)] {
                    chart.draw_series(std::iter::once(PathElement::new(
                        vec![(c, a), (c, b)],
                        arm.colour.stroke_width(1),
                    )))?;
                    chart.draw_series(std::iter::once(PathElement::new(
                        vec![(c - w * 0.4, b), (c + w * 0.4, b)],
                        arm.colour.stroke_width(2),
                    )))?;
                }
            }
        }
        root.present()?;
    }
    Ok(svg)
}

/// A step function as the corners of its graph over [0, end] h, scaled.
fn steps(f: &crate::model::StepFunction, scale: f64, end: f64) -> Vec<(f64, f64)> {
    let mut pts = vec![(0.0, f.initial * scale)];
    for &(t, v) in &f.changes {
        if t <= end {
            pts.push((t, pts.last().map_or(0.0, |p| p.1)));
            pts.push((t, v * scale));
        }
    }
    pts.push((end, pts.last().map_or(0.0, |p| p.1)));
    pts
}

/// The part of a step graph up to `t_h`, ending at `t_h`.
fn before(pts: &[(f64, f64)], t_h: f64) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = pts.iter().copied().take_while(|p| p.0 <= t_h).collect();
    if let Some(&last) = out.last() {
        out.push((t_h, last.1));
    }
    out
}

/// The part of a step graph from `t_h` on, starting at `t_h`.
fn after(pts: &[(f64, f64)], t_h: f64) -> Vec<(f64, f64)> {
    let start = pts.iter().rev().find(|p| p.0 <= t_h).map_or(0.0, |p| p.1);
    let mut out = vec![(t_h, start)];
    out.extend(pts.iter().copied().filter(|p| p.0 > t_h));
    out
}

/// BG, insulin and feed of a few patients under each arm (the paper's Figure S1).
pub fn traces(
    outcomes: &[&PatientOutcome],
    arms: &[ArmStyle],
    feed: &[&crate::model::StepFunction],
    t: TargetRange,
    title: &str,
) -> Result<String, Error> {
    const END_H: f64 = 48.0;
    let mut svg = String::new();
    {
        let rows = outcomes.len().max(1);
        let root = SVGBackend::with_string(&mut svg, (1200, 80 + 300 * rows as u32)).into_drawing_area();
        root.fill(&WHITE)?;
        let root = root.titled(title, (FONT, 20))?;
        let (key, body) = root.split_vertically(64);
        let mut first = vec![(Swatch::Line(BLACK), "training window (first 24 h): BG and insulin".to_string())];
        first.extend(arms.iter().map(|a| (Swatch::Line(a.colour), format!("{} arm: BG and insulin", a.label))));
        first.push((Swatch::Line(GREY), "tube feed, mL/h / 10".to_string()));
        legend_row(&key, 4, &first)?;
        let mut second = vec![(Swatch::Heading, "BG regions (mg/dL):".to_string())];
        second.extend(band_items(t));
        legend_row(&key, 30, &second)?;
        let cells = body.split_evenly((rows, 2));
        for (k, o) in outcomes.iter().enumerate() {
            let mut bg = ChartBuilder::on(&cells[2 * k])
                .caption(format!("virtual patient {}: BG", o.id), (FONT, 15))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(64)
                .build_cartesian_2d(0.0..END_H, 0.0..BG_TOP)?;
            bg.configure_mesh()
                .light_line_style(TRANSPARENT)
                .x_desc("hours")
                .y_desc("BG (mg/dL)")
                .x_label_formatter(&whole)
                .y_label_formatter(&whole)
                .draw()?;
            bands(&mut bg, (0.0, END_H), t)?;
            let training: Vec<(f64, f64)> = o.training_bg.iter().map(|g| (g.t_h, g.glucose_mg_dl)).collect();
            bg.draw_series(LineSeries::new(training.clone(), BLACK.stroke_width(2)))?;
            for arm in arms {
                let Some(a) = arm.of(o) else { continue };
                let mut pts = vec![*training.last().unwrap_or(&(END_H / 2.0, 0.0))];
                pts.extend(a.eval_times_h.iter().copied().zip(a.eval_bg_mg_dl.iter().copied()));
                bg.draw_series(LineSeries::new(pts.clone(), arm.colour.stroke_width(2)))?;
                bg.draw_series(pts.iter().map(|&p| Circle::new(p, 2, arm.colour.filled())))?;
            }

            let mut ins = ChartBuilder::on(&cells[2 * k + 1])
                .caption(format!("virtual patient {}: insulin and feed", o.id), (FONT, 15))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(64)
                .build_cartesian_2d(0.0..END_H, 0.0..RATE_TOP)?;
            ins.configure_mesh()
                .light_line_style(TRANSPARENT)
                .x_desc("hours")
                .y_desc("insulin U/h; feed mL/h / 10")
                .x_label_formatter(&whole)
                .y_label_formatter(&whole)
                .draw()?;
            if let Some(f) = feed.get(k) {
                ins.draw_series(LineSeries::new(steps(f, FEED_SCALE, END_H), GREY.stroke_width(2)))?;
            }
            // The training window's insulin is shared by every arm: black up to its end, then
            // each arm's own.
            let split_h = o.training_bg.last().map_or(END_H / 2.0, |g| g.t_h);
            if let Some(first) = arms.first().and_then(|a| a.of(o)) {
                let shared = steps(&first.insulin_u_per_h, 1.0, END_H);
                ins.draw_series(LineSeries::new(before(&shared, split_h), BLACK.stroke_width(2)))?;
            }
            for arm in arms {
                let Some(a) = arm.of(o) else { continue };
                let own = steps(&a.insulin_u_per_h, 1.0, END_H);
                ins.draw_series(LineSeries::new(after(&own, split_h), arm.colour.stroke_width(2)))?;
            }
        }
        root.present()?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::model::{Observation, StepFunction};
    use crate::sim::trial::Intervention;

    fn outcome(id: usize, shift: f64) -> PatientOutcome {
        let arm = |offset: f64| Arm {
            eval_times_h: (1..=24).map(|k| 24.0 + k as f64).collect(),
            eval_bg_mg_dl: (1..=24).map(|k| 120.0 + shift + offset + 3.0 * (k % 5) as f64).collect(),
            interventions: vec![Intervention {
                t_h: 24.0,
                rate_u_per_h: 2.0,
                dextrose_g: None,
                fallback: false,
                equilibrium_cap_u_per_h: None,
                surprise: false,
                next_check_h: None,
                held_by: None,
            }],
            insulin_u_per_h: StepFunction { initial: 1.0, changes: vec![(24.0, 2.0 + offset / 10.0)] },
            forecasts: Vec::new(),
            fits: 0,
            fits_at_bound: 0,
            scored_unmeasured: 0,
            windows: Vec::new(),
            requests: Vec::new(),
        };
        PatientOutcome {
            id,
            group: 0,
            protocol: "A".into(),
            training_bg: (0..=12).map(|k| Observation { t_h: 2.0 * k as f64, glucose_mg_dl: 150.0 + shift }).collect(),
            protocol_arm: arm(0.0),
            controller_arms: vec![
                crate::sim::trial::ControllerArm { controller: ControllerKind::Paper, arm: arm(10.0) },
                crate::sim::trial::ControllerArm { controller: ControllerKind::RiskBounded, arm: arm(-10.0) },
            ],
        }
    }

    /// `(x, y, font size, text)` of every text element of a plotters SVG.
    fn texts(svg: &str) -> Vec<(f64, f64, f64, String)> {
        let attr = |tag: &str, name: &str| -> f64 {
            let from = tag.find(&format!(" {name}=\"")).map(|i| i + name.len() + 3).unwrap();
            tag[from..].split('"').next().unwrap().parse().unwrap()
        };
        svg.split("<text")
            .skip(1)
            .map(|chunk| {
                let (tag, rest) = chunk.split_once('>').unwrap();
                let body = rest.split("</text>").next().unwrap().trim().to_string();
                (attr(tag, "x"), attr(tag, "y"), attr(tag, "font-size"), body)
            })
            .collect()
    }

    /// Top of the highest band rectangle (the plotting areas start there).
    fn first_band_top(svg: &str) -> f64 {
        svg.lines()
            .filter(|l| l.starts_with("<rect") && l.contains("opacity=\"0.35\""))
            .map(|l| l.split(" y=\"").nth(1).unwrap().split('"').next().unwrap().parse::<f64>().unwrap())
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn legends_sit_above_the_data_without_overlapping_and_ticks_are_whole_numbers() {
        let outcomes = [outcome(0, 0.0), outcome(1, 30.0), outcome(2, -20.0)];
        let refs: Vec<&PatientOutcome> = outcomes.iter().collect();
        let feed = StepFunction { initial: 50.0, changes: vec![(30.0, 0.0)] };
        let t = TargetRange { low: 120.0, high: 150.0 };
        let boxes = box_plots(&refs, &trial_arms(&ControllerKind::ALL), t, "box plots").unwrap();
        let traces = traces(&refs, &trial_arms(&ControllerKind::ALL), &[&feed, &feed, &feed], t, "traces").unwrap();
        for (svg, legend) in [
            (
                &boxes,
                vec![
                    "protocol arm",
                    "LQG arm",
                    "target 120-150",
                    "severe &lt; 40 / &gt; 400",
                    "Box: 25th to 75th percentile",
                ],
            ),
            (
                &traces,
                vec!["training window (first 24 h): BG and insulin", "tube feed, mL/h / 10", "LQG arm: BG and insulin"],
            ),
        ] {
            let all = texts(svg);
            let top = first_band_top(svg);
            assert!(top.is_finite());
            for want in &legend {
                let found: Vec<_> = all.iter().filter(|t| t.3.starts_with(want)).collect();
                assert_eq!(found.len(), 1, "legend entry {want:?}");
                assert!(found[0].1 + found[0].2 < top, "{want:?} at y {} reaches the plots at {top}", found[0].1);
            }
            // Entries on one legend row do not overlap (0.6 em per character is generous).
            let mut rows: Vec<&(f64, f64, f64, String)> =
                all.iter().filter(|t| t.1 + t.2 < top && t.1 > 20.0).collect();
            rows.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.total_cmp(&b.0)));
            for pair in rows.windows(2) {
                if (pair[0].1 - pair[1].1).abs() < 1e-9 {
                    let end = pair[0].0 + pair[0].3.chars().count() as f64 * pair[0].2 * 0.6;
                    assert!(end < pair[1].0, "{:?} runs into {:?}", pair[0].3, pair[1].3);
                }
            }
            // Tick labels are whole numbers: `450`, never `450.0`.
            let numbers: Vec<&String> = all.iter().map(|t| &t.3).filter(|s| s.parse::<f64>().is_ok()).collect();
            assert!(numbers.iter().any(|s| s.as_str() == "450"), "the BG axis is labelled to 450");
            assert!(numbers.iter().all(|s| !s.contains('.')), "{numbers:?}");
        }
        // Every arm is named under the boxes of each of the four panels.
        for arm in trial_arms(&ControllerKind::ALL) {
            assert_eq!(texts(&boxes).iter().filter(|t| t.3 == arm.label).count(), 4, "{}", arm.label);
        }
    }

    #[test]
    fn quartiles_interpolate_linearly() {
        assert_eq!(five_numbers(&[4.0, 1.0, 3.0, 2.0, 5.0]), Some([1.0, 2.0, 3.0, 4.0, 5.0]));
        let q = five_numbers(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!((q[1] - 1.75).abs() < 1e-12 && (q[2] - 2.5).abs() < 1e-12 && (q[3] - 3.25).abs() < 1e-12);
        assert_eq!(five_numbers(&[]), None);
    }
}
