//! The data the MSG model is fitted to: glucose observations and piecewise-constant inputs on
//! a common time axis (hours), and the merged event grid on which the model is stepped exactly.

/// A piecewise-constant input, such as an insulin rate (U/h) or a nutrition rate (mg/dL/h).
///
/// `initial` holds before the first change; each change `(t_h, value)` holds from `t_h` until
/// the next change. Changes are sorted by time.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize)]
pub struct StepFunction {
    /// Value in force before the first change.
    pub initial: f64,
    /// `(time_h, value)` pairs, strictly increasing in time.
    pub changes: Vec<(f64, f64)>,
}

impl StepFunction {
    /// A function that is `value` everywhere.
    pub fn constant(value: f64) -> Self {
        Self { initial: value, changes: Vec::new() }
    }

    /// The value in force at `t_h` (a change at exactly `t_h` is already in force).
    pub fn value_at(&self, t_h: f64) -> f64 {
        // Index of the first change strictly after t_h.
        let k = self.changes.partition_point(|&(t, _)| t <= t_h);
        if k == 0 { self.initial } else { self.changes[k - 1].1 }
    }

    /// Change times strictly inside `(from_h, to_h)`.
    pub fn change_times_between(&self, from_h: f64, to_h: f64) -> impl Iterator<Item = f64> + '_ {
        let start = self.changes.partition_point(|&(t, _)| t <= from_h);
        self.changes[start..].iter().map(|&(t, _)| t).take_while(move |&t| t < to_h)
    }

    /// From `t_h` on, the value is `value`: later changes are dropped. The one way the trial and
    /// the ward set a rate, so the changes stay sorted with no two at one time.
    pub fn set_from(&mut self, t_h: f64, value: f64) {
        self.changes.retain(|&(t, _)| t < t_h - 1e-9);
        self.changes.push((t_h, value));
    }

    /// `value` on `[start_h, end_h)`, then the value that was in force at `end_h`: an
    /// interruption (a feed stop). Changes inside the interval are dropped.
    pub fn set_between(&mut self, start_h: f64, end_h: f64, value: f64) {
        let resume = self.value_at(end_h);
        self.changes.retain(|&(t, _)| t < start_h - 1e-9 || t > end_h + 1e-9);
        let at = self.changes.partition_point(|&(t, _)| t < start_h);
        self.changes.splice(at..at, [(start_h, value), (end_h, resume)]);
    }

    /// Adds `value` on `[start_h, end_h)` (an `end_h` of infinity: from `start_h` on), keeping
    /// every other value; a start before every change adds to `initial` too.
    pub fn add_between(&mut self, start_h: f64, end_h: f64, value: f64) {
        for t in [start_h, end_h] {
            if t.is_finite() && !self.changes.iter().any(|&(c, _)| (c - t).abs() < 1e-12) {
                let v = self.value_at(t);
                let at = self.changes.partition_point(|&(c, _)| c < t);
                self.changes.insert(at, (t, v));
            }
        }
        let inside = |t: f64| t >= start_h - 1e-12 && t < end_h - 1e-12;
        if start_h == f64::NEG_INFINITY {
            self.initial += value;
        }
        for (t, v) in &mut self.changes {
            if inside(*t) {
                *v += value;
            }
        }
    }

    /// True when the function is non-zero anywhere on `[from_h, to_h)`.
    pub fn any_nonzero_on(&self, from_h: f64, to_h: f64) -> bool {
        self.value_at(from_h) > 0.0 || self.change_times_between(from_h, to_h).any(|t| self.value_at(t) > 0.0)
    }
}

/// One blood-glucose measurement.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Observation {
    /// Time of the measurement (hours on the data's axis).
    pub t_h: f64,
    /// Measured blood glucose (mg/dL).
    pub glucose_mg_dl: f64,
}

/// A patient's data on one time axis: what the MSG model is identified from.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PatientData {
    /// Glucose measurements, strictly increasing in time.
    pub glucose: Vec<Observation>,
    /// IV insulin infusion rate (U/h).
    pub insulin_u_per_h: StepFunction,
    /// Glucose appearance from enteral nutrition (mg/dL/h).
    pub nutrition_mg_dl_per_h: StepFunction,
}

/// A span between grid points with constant inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// Length of the span (h), > 0.
    pub h: f64,
    /// Nutrition over the span (mg/dL/h).
    pub d_mg_dl_per_h: f64,
    /// Insulin over the span (U/h).
    pub i_u_per_h: f64,
}

/// The inputs between two consecutive glucose measurements, as segments.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    /// Glucose at the start (mg/dL): the conditioning value.
    pub from_mg_dl: f64,
    /// Glucose at the end (mg/dL): the value scored.
    pub to_mg_dl: f64,
    /// Range of `EventGrid::segments` covering the interval.
    pub segments: (usize, usize),
}

/// The merged event grid between the first and the last glucose measurement.
///
/// Every time at which something happens (a measurement, an insulin change, a nutrition change)
/// splits the axis; inside each segment both inputs are constant, so the MSG model can be stepped
/// exactly. Built once per window; the likelihood is then evaluated for many parameter values.
#[derive(Debug, Clone, PartialEq)]
pub struct EventGrid {
    /// All segments, in time order.
    pub segments: Vec<Segment>,
    /// One entry per pair of consecutive measurements.
    pub intervals: Vec<Interval>,
    /// Number of glucose measurements the grid was built from.
    pub observations: usize,
}

impl EventGrid {
    /// Builds the grid from the data. Needs no particular number of measurements: with fewer
    /// than two, it has no intervals.
    pub fn new(data: &PatientData) -> Self {
        let mut segments = Vec::new();
        let mut intervals = Vec::with_capacity(data.glucose.len().saturating_sub(1));
        for pair in data.glucose.windows(2) {
            let (from, to) = (pair[0], pair[1]);
            let start = segments.len();
            let mut cuts: Vec<f64> = data
                .insulin_u_per_h
                .change_times_between(from.t_h, to.t_h)
                .chain(data.nutrition_mg_dl_per_h.change_times_between(from.t_h, to.t_h))
                .collect();
            cuts.sort_by(f64::total_cmp);
            cuts.dedup_by(|a, b| (*a - *b).abs() < 1e-12);
            let mut left = from.t_h;
            for right in cuts.into_iter().chain(std::iter::once(to.t_h)) {
                if right - left > 0.0 {
                    segments.push(Segment {
                        h: right - left,
                        d_mg_dl_per_h: data.nutrition_mg_dl_per_h.value_at(left),
                        i_u_per_h: data.insulin_u_per_h.value_at(left),
                    });
                }
                left = right;
            }
            intervals.push(Interval {
                from_mg_dl: from.glucose_mg_dl,
                to_mg_dl: to.glucose_mg_dl,
                segments: (start, segments.len()),
            });
        }
        Self { segments, intervals, observations: data.glucose.len() }
    }

    /// The segments of one interval.
    pub fn interval_segments(&self, interval: &Interval) -> &[Segment] {
        &self.segments[interval.segments.0..interval.segments.1]
    }

    /// True when some segment has a non-zero insulin rate.
    pub fn has_insulin(&self) -> bool {
        self.segments.iter().any(|s| s.i_u_per_h > 0.0)
    }

    /// True when the nutrition rate changes somewhere on the grid.
    pub fn has_nutrition_change(&self) -> bool {
        self.segments.windows(2).any(|w| (w[0].d_mg_dl_per_h - w[1].d_mg_dl_per_h).abs() > 1e-12)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_abs_diff_eq;

    #[test]
    fn adding_a_pulse_raises_only_its_interval() {
        let mut f = StepFunction { initial: 1.0, changes: vec![(2.0, 3.0), (5.0, 0.0)] };
        f.add_between(1.0, 3.0, 10.0);
        assert_abs_diff_eq!(f.value_at(0.5), 1.0);
        assert_abs_diff_eq!(f.value_at(1.0), 11.0);
        assert_abs_diff_eq!(f.value_at(2.5), 13.0);
        assert_abs_diff_eq!(f.value_at(3.0), 3.0);
        assert_abs_diff_eq!(f.value_at(5.5), 0.0);
        f.add_between(4.0, f64::INFINITY, 2.0);
        assert_abs_diff_eq!(f.value_at(4.5), 5.0);
        assert_abs_diff_eq!(f.value_at(9.0), 2.0);
    }

    #[test]
    fn a_change_is_in_force_from_its_own_time() {
        let f = StepFunction { initial: 1.0, changes: vec![(2.0, 3.0), (5.0, 0.0)] };
        assert_abs_diff_eq!(f.value_at(1.999), 1.0);
        assert_abs_diff_eq!(f.value_at(2.0), 3.0);
        assert_abs_diff_eq!(f.value_at(4.0), 3.0);
        assert_abs_diff_eq!(f.value_at(5.0), 0.0);
        assert!(!f.any_nonzero_on(5.0, 9.0));
        assert!(f.any_nonzero_on(4.0, 9.0));
    }

    #[test]
    fn the_grid_splits_intervals_at_every_input_change() {
        let data = PatientData {
            glucose: vec![
                Observation { t_h: 0.0, glucose_mg_dl: 150.0 },
                Observation { t_h: 2.0, glucose_mg_dl: 160.0 },
                Observation { t_h: 3.0, glucose_mg_dl: 170.0 },
            ],
            insulin_u_per_h: StepFunction { initial: 1.0, changes: vec![(0.5, 2.0), (2.0, 3.0)] },
            nutrition_mg_dl_per_h: StepFunction { initial: 10.0, changes: vec![(0.5, 20.0), (2.5, 0.0)] },
        };
        let grid = EventGrid::new(&data);
        let hs: Vec<f64> = grid.segments.iter().map(|s| s.h).collect();
        assert_eq!(hs, vec![0.5, 1.5, 0.5, 0.5]);
        assert_abs_diff_eq!(grid.segments[1].i_u_per_h, 2.0);
        assert_abs_diff_eq!(grid.segments[2].i_u_per_h, 3.0);
        assert_abs_diff_eq!(grid.segments[3].d_mg_dl_per_h, 0.0);
        assert_eq!(grid.intervals.len(), 2);
        assert_eq!(grid.intervals[1].segments, (2, 4));
        assert!(grid.has_insulin());
        assert!(grid.has_nutrition_change());
    }
}
