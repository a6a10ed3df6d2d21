//! Which controller: the one identity that names, labels, colours and seeds a controller's arm.
//! Everything that differs by controller and is not its arithmetic (the command line's name, the
//! label in tables and figures, the colour of its boxes, the trial's random stream for its
//! meter, whether its windows carry the chart's rescues) is a method here, so adding a
//! controller is an arm of this enum and of [`super::Controller`], and the compiler lists the
//! rest.

use serde::Serialize;

/// A controller's identity, without its settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    /// The paper's LQG.
    Paper,
    /// The risk-bounded LQG (`spec/risk-aware.md`).
    RiskBounded,
}

impl ControllerKind {
    /// Every controller, in the order the trial runs and reports them.
    pub const ALL: [ControllerKind; 2] = [ControllerKind::Paper, ControllerKind::RiskBounded];

    /// The stable name: `--controller`, audit records, the trial's JSON.
    pub fn name(self) -> &'static str {
        match self {
            ControllerKind::Paper => "paper",
            ControllerKind::RiskBounded => "risk-bounded",
        }
    }

    /// The kind of that name.
    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// How tables name its arm (the paper's controller is "LQG", as in the paper).
    pub fn label(self) -> &'static str {
        match self {
            ControllerKind::Paper => "LQG",
            ControllerKind::RiskBounded => "risk-bounded LQG",
        }
    }

    /// The shorter name in a figure's legend.
    pub fn legend(self) -> &'static str {
        match self {
            ControllerKind::Paper => "LQG",
            ControllerKind::RiskBounded => "risk-bounded",
        }
    }

    /// The arm's colour in figures (red, green, blue).
    pub fn colour(self) -> (u8, u8, u8) {
        match self {
            ControllerKind::Paper => (200, 80, 0),
            ControllerKind::RiskBounded => (20, 140, 90),
        }
    }

    /// The arm's column name in the trial's CSV (`lqg` for the paper's, as the paper wrote it).
    pub fn column(self) -> &'static str {
        match self {
            ControllerKind::Paper => "lqg",
            ControllerKind::RiskBounded => "risk-bounded",
        }
    }

    /// The trial's random stream for this arm's meter (the chart's arm uses 1): fixed per
    /// controller, so that an arm's readings do not depend on which other arms run.
    pub fn stream(self) -> u64 {
        match self {
            ControllerKind::Paper => 2,
            ControllerKind::RiskBounded => 3,
        }
    }

    /// Whether the windows this controller decides on carry the chart's dextrose rescues (the
    /// paper's controller does not model dextrose, and its arm stays as the paper ran it).
    pub fn sees_dextrose(self) -> bool {
        match self {
            ControllerKind::Paper => false,
            ControllerKind::RiskBounded => true,
        }
    }
}

impl std::fmt::Display for ControllerKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_back_and_streams_are_distinct() {
        for k in ControllerKind::ALL {
            assert_eq!(ControllerKind::parse(k.name()), Some(k));
            assert_eq!(serde_json::to_value(k).unwrap(), k.name());
        }
        assert_eq!(ControllerKind::parse("lqg"), None);
        let mut streams: Vec<u64> = ControllerKind::ALL.iter().map(|k| k.stream()).collect();
        streams.dedup();
        assert_eq!(streams.len(), ControllerKind::ALL.len());
        assert!(!streams.contains(&1), "stream 1 is the chart's");
    }
}
