//! SVG figures with plotters: box plots over the region colours (the paper's Figure 3) and
//! example traces under both arms (its Figure S1). Deterministic output for a given input.

use plotters::prelude::*;

use crate::evaluation::regions::Region;
use crate::protocol::TargetRange;
use crate::sim::trial::PatientOutcome;

/// Top of the BG axes (mg/dL).
const BG_TOP: f64 = 450.0;

fn region_colour(r: Region) -> RGBColor {
    match r {
        Region::SevereHypoglycaemia => RGBColor(214, 39, 40),
        Region::ModerateHypoglycaemia => RGBColor(255, 127, 14),
        Region::MildHypoglycaemia => RGBColor(255, 221, 113),
        Region::Target => RGBColor(152, 223, 138),
        Region::MildHyperglycaemia => RGBColor(255, 221, 113),
        Region::ModerateHyperglycaemia => RGBColor(255, 127, 14),
        Region::SevereHyperglycaemia => RGBColor(214, 39, 40),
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

fn bands<DB: DrawingBackend>(
    chart: &mut ChartContext<
        '_,
        DB,
        Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
    >,
    x: (f64, f64),
    t: TargetRange,
) -> Result<(), Error>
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

/// Box plots of per-patient minimum, maximum and mean BG, and of all BG values, per arm.
pub fn box_plots(outcomes: &[&PatientOutcome], t: TargetRange, title: &str) -> Result<String, Error> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1200, 480)).into_drawing_area();
        root.fill(&WHITE)?;
        let root = root.titled(title, ("sans-serif", 20))?;
        let panels = root.split_evenly((1, 4));
        let stat = |f: fn(&crate::sim::trial::Arm) -> Option<f64>, lqg: bool| -> Vec<f64> {
            outcomes.iter().filter_map(|o| f(if lqg { &o.lqg_arm } else { &o.protocol_arm })).collect()
        };
        let all = |lqg: bool| -> Vec<f64> {
            outcomes
                .iter()
                .flat_map(|o| (if lqg { &o.lqg_arm } else { &o.protocol_arm }).eval_bg_mg_dl.clone())
                .collect()
        };
        let data: [(&str, Vec<f64>, Vec<f64>); 4] = [
            (
                "Minimum BG",
                stat(|a| a.min_max_mean().map(|m| m.0), false),
                stat(|a| a.min_max_mean().map(|m| m.0), true),
            ),
            (
                "Maximum BG",
                stat(|a| a.min_max_mean().map(|m| m.1), false),
                stat(|a| a.min_max_mean().map(|m| m.1), true),
            ),
            ("Mean BG", stat(|a| a.min_max_mean().map(|m| m.2), false), stat(|a| a.min_max_mean().map(|m| m.2), true)),
            ("All BG", all(false), all(true)),
        ];
        for (panel, (name, protocol, lqg)) in panels.iter().zip(data) {
            let mut chart = ChartBuilder::on(panel)
                .caption(name, ("sans-serif", 16))
                .margin(8)
                .x_label_area_size(28)
                .y_label_area_size(44)
                .build_cartesian_2d(0.0..2.0, 0.0..BG_TOP)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(5)
                .x_label_formatter(&|x: &f64| match (x * 2.0).round() as i64 {
                    1 => "Protocol".to_string(),
                    3 => "LQG".to_string(),
                    _ => String::new(),
                })
                .y_desc("mg/dL")
                .draw()?;
            bands(&mut chart, (0.0, 2.0), t)?;
            for (k, values) in [protocol, lqg].iter().enumerate() {
                let Some([lo, q1, med, q3, hi]) = five_numbers(values) else { continue };
                let c = k as f64 + 0.5;
                let colour = if k == 0 { BLUE } else { RGBColor(200, 80, 0) };
                chart.draw_series(std::iter::once(Rectangle::new(
                    [(c - 0.25, q1), (c + 0.25, q3)],
                    colour.stroke_width(2),
                )))?;
                chart.draw_series(std::iter::once(PathElement::new(
                    vec![(c - 0.25, med), (c + 0.25, med)],
                    colour.stroke_width(3),
                )))?;
                for (a, b) in [(q3, hi), (q1, lo)] {
                    chart
                        .draw_series(std::iter::once(PathElement::new(vec![(c, a), (c, b)], colour.stroke_width(1))))?;
                    chart.draw_series(std::iter::once(PathElement::new(
                        vec![(c - 0.1, b), (c + 0.1, b)],
                        colour.stroke_width(1),
                    )))?;
                }
            }
        }
        root.present()?;
    }
    Ok(svg)
}

/// BG, insulin and feed of a few patients under both arms (the paper's Figure S1).
pub fn traces(
    outcomes: &[&PatientOutcome],
    feed: &[&crate::model::StepFunction],
    t: TargetRange,
    title: &str,
) -> Result<String, Error> {
    let mut svg = String::new();
    {
        let rows = outcomes.len().max(1);
        let root = SVGBackend::with_string(&mut svg, (1200, 300 * rows as u32)).into_drawing_area();
        root.fill(&WHITE)?;
        let root = root.titled(title, ("sans-serif", 20))?;
        let cells = root.split_evenly((rows, 2));
        for (k, o) in outcomes.iter().enumerate() {
            let mut bg = ChartBuilder::on(&cells[2 * k])
                .caption(format!("virtual patient {}: BG", o.id), ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(26)
                .y_label_area_size(44)
                .build_cartesian_2d(0.0..48.0, 0.0..BG_TOP)?;
            bg.configure_mesh().x_desc("h").y_desc("mg/dL").draw()?;
            bands(&mut bg, (0.0, 48.0), t)?;
            let training: Vec<(f64, f64)> = o.training_bg.iter().map(|g| (g.t_h, g.glucose_mg_dl)).collect();
            bg.draw_series(LineSeries::new(training.clone(), BLACK.stroke_width(2)))?
                .label("training window")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(2)));
            for (arm, colour, label) in [(&o.protocol_arm, BLUE, "protocol"), (&o.lqg_arm, RGBColor(200, 80, 0), "LQG")]
            {
                let mut pts = vec![*training.last().unwrap_or(&(24.0, 0.0))];
                pts.extend(arm.eval_times_h.iter().copied().zip(arm.eval_bg_mg_dl.iter().copied()));
                bg.draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], colour.stroke_width(2)));
                bg.draw_series(pts.iter().map(|&p| Circle::new(p, 2, colour.filled())))?;
            }
            bg.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;

            let mut ins = ChartBuilder::on(&cells[2 * k + 1])
                .caption("insulin (U/h) and feed (mL/h / 10)", ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(26)
                .y_label_area_size(44)
                .build_cartesian_2d(0.0..48.0, 0.0..16.0)?;
            ins.configure_mesh().x_desc("h").draw()?;
            let steps = |f: &crate::model::StepFunction, scale: f64| -> Vec<(f64, f64)> {
                let mut pts = vec![(0.0, f.initial * scale)];
                for &(t, v) in &f.changes {
                    if t <= 48.0 {
                        pts.push((t, pts.last().map_or(0.0, |p| p.1)));
                        pts.push((t, v * scale));
                    }
                }
                pts.push((48.0, pts.last().map_or(0.0, |p| p.1)));
                pts
            };
            if let Some(f) = feed.get(k) {
                ins.draw_series(LineSeries::new(steps(f, 0.1), RGBColor(120, 120, 120).stroke_width(2)))?;
            }
            ins.draw_series(LineSeries::new(steps(&o.protocol_arm.insulin_u_per_h, 1.0), BLUE.stroke_width(2)))?;
            ins.draw_series(LineSeries::new(
                steps(&o.lqg_arm.insulin_u_per_h, 1.0),
                RGBColor(200, 80, 0).stroke_width(2),
            ))?;
        }
        root.present()?;
    }
    Ok(svg)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quartiles_interpolate_linearly() {
        assert_eq!(five_numbers(&[4.0, 1.0, 3.0, 2.0, 5.0]), Some([1.0, 2.0, 3.0, 4.0, 5.0]));
        let q = five_numbers(&[1.0, 2.0, 3.0, 4.0]).unwrap();
        assert!((q[1] - 1.75).abs() < 1e-12 && (q[2] - 2.5).abs() < 1e-12 && (q[3] - 3.25).abs() < 1e-12);
        assert_eq!(five_numbers(&[]), None);
    }
}
