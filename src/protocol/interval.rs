//! Intervals on the real line as a chart writes them: `[120, 150]`, `(150, 200)`, `>= 200`,
//! `< -80`, `any`.

use std::fmt;
use std::str::FromStr;

/// A possibly unbounded interval with open or closed ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    /// Lower end (`-inf` when unbounded).
    pub lo: f64,
    /// Whether `lo` itself belongs to the interval.
    pub lo_closed: bool,
    /// Upper end (`inf` when unbounded).
    pub hi: f64,
    /// Whether `hi` itself belongs to the interval.
    pub hi_closed: bool,
}

impl Interval {
    /// The whole real line.
    pub const ANY: Interval = Interval { lo: f64::NEG_INFINITY, lo_closed: false, hi: f64::INFINITY, hi_closed: false };

    /// True when `x` lies in the interval.
    pub fn contains(&self, x: f64) -> bool {
        let above = if self.lo_closed { x >= self.lo } else { x > self.lo };
        let below = if self.hi_closed { x <= self.hi } else { x < self.hi };
        above && below
    }

    /// The finite ends, for building the representative points of a coverage check.
    pub fn finite_ends(&self) -> impl Iterator<Item = f64> {
        [self.lo, self.hi].into_iter().filter(|x| x.is_finite())
    }
}

/// Why an interval did not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("not an interval: {0:?} (write e.g. \"[120, 150]\", \"(150, 200)\", \">= 200\", \"< -80\" or \"any\")")]
pub struct IntervalError(pub String);

impl FromStr for Interval {
    type Err = IntervalError;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let err = || IntervalError(text.to_string());
        let s = text.trim();
        if s == "any" {
            return Ok(Interval::ANY);
        }
        let number = |t: &str| -> Result<f64, IntervalError> {
            match t.trim() {
                "inf" | "+inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                other => other.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(err),
            }
        };
        for (op, make) in [
            (">=", (|x| Interval { lo: x, lo_closed: true, ..Interval::ANY }) as fn(f64) -> Interval),
            ("<=", |x| Interval { hi: x, hi_closed: true, ..Interval::ANY }),
            (">", |x| Interval { lo: x, lo_closed: false, ..Interval::ANY }),
            ("<", |x| Interval { hi: x, hi_closed: false, ..Interval::ANY }),
        ] {
            if let Some(rest) = s.strip_prefix(op) {
                let x = number(rest)?;
                return if x.is_finite() { Ok(make(x)) } else { Err(err()) };
            }
        }
        let lo_closed = match s.chars().next() {
            Some('[') => true,
            Some('(') => false,
            _ => return Err(err()),
        };
        let hi_closed = match s.chars().last() {
            Some(']') => true,
            Some(')') => false,
            _ => return Err(err()),
        };
        let inner = &s[1..s.len() - 1];
        let (a, b) = inner.split_once(',').ok_or_else(err)?;
        let (lo, hi) = (number(a)?, number(b)?);
        let closed_infinite = (lo_closed && lo.is_infinite()) || (hi_closed && hi.is_infinite());
        let empty = lo > hi || ((lo - hi).abs() < f64::EPSILON && !(lo_closed && hi_closed));
        if closed_infinite || empty {
            return Err(err());
        }
        Ok(Interval { lo, lo_closed, hi, hi_closed })
    }
}

impl fmt::Display for Interval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.lo.is_finite(), self.hi.is_finite()) {
            (false, false) => write!(f, "any"),
            (true, false) => write!(f, "{} {}", if self.lo_closed { ">=" } else { ">" }, self.lo),
            (false, true) => write!(f, "{} {}", if self.hi_closed { "<=" } else { "<" }, self.hi),
            (true, true) => write!(
                f,
                "{}{}, {}{}",
                if self.lo_closed { '[' } else { '(' },
                self.lo,
                self.hi,
                if self.hi_closed { ']' } else { ')' }
            ),
        }
    }
}

impl<'de> serde::Deserialize<'de> for Interval {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_written_form_parses_with_the_right_ends() {
        let i: Interval = "[100, 120)".parse().unwrap();
        assert!(i.contains(100.0) && i.contains(119.99) && !i.contains(120.0) && !i.contains(99.9));
        let i: Interval = "(150, 200)".parse().unwrap();
        assert!(!i.contains(150.0) && i.contains(150.01) && !i.contains(200.0));
        let i: Interval = ">= 200".parse().unwrap();
        assert!(i.contains(200.0) && i.contains(1e9) && !i.contains(199.9));
        let i: Interval = "< -80".parse().unwrap();
        assert!(i.contains(-80.01) && !i.contains(-80.0));
        let i: Interval = "(-inf, 0]".parse().unwrap();
        assert!(i.contains(-1e12) && i.contains(0.0) && !i.contains(0.001));
        assert!("any".parse::<Interval>().unwrap().contains(-3.0));
    }

    #[test]
    fn malformed_or_empty_intervals_are_refused() {
        for bad in
            ["", "[1, 2", "1, 2]", "[2, 1]", "(1, 1]", "[-inf, 3]", ">= inf", "between 1 and 2", "[a, b]", "[1 2]"]
        {
            assert!(bad.parse::<Interval>().is_err(), "{bad:?} parsed");
        }
    }

    #[test]
    fn display_round_trips() {
        for s in ["[100, 120)", "(150, 200)", ">= 200", "< -80", "any", "(100, 140]"] {
            let i: Interval = s.parse().unwrap();
            assert_eq!(i.to_string().parse::<Interval>().unwrap(), i);
        }
    }
}
