//! The controller abstraction: which controller turns the fitted model and the state estimate
//! into a rate. The engine asks [`Controller::advise`] and never branches on the kind itself;
//! the kind and its settings are recorded with every recommendation.
//!
//! Two controllers: the paper's LQG ([`super::paper_lqg`]) and the risk-bounded LQG
//! ([`super::risk_bounded_lqg`], the default). The wire format keeps its historical field names
//! (`lqg`, `forecast.lqg`) whichever controller is configured.

use serde::Serialize;

use super::{
    ControlAdvice, ControlInputs, ControllerKind, Envelope, LqrWeights, RiskSettings, paper_lqg, risk_bounded_lqg,
};

/// A configured controller.
// The risk-bounded variant carries its settings (a ward's recalibration among them, some 200
// bytes): a controller is configured once and copied per decision, never stored in bulk, so
// the size does not matter and keeping it `Copy` keeps the settings plain values.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "name", rename_all = "kebab-case")]
pub enum Controller {
    /// The paper's LQG: LQR over the hold interval on the Kalman estimate, capped and guarded.
    Paper {
        /// The LQR's weights.
        weights: LqrWeights,
    },
    /// The paper's LQG aimed at mid-range and held inside hypoglycaemia-risk bounds, with the
    /// next check from the forecast (`spec/risk-aware.md`).
    RiskBounded {
        /// The LQR's weights.
        weights: LqrWeights,
        /// The bounds' settings.
        risk: RiskSettings,
    },
}

impl Default for Controller {
    /// The risk-bounded controller with the spec's defaults.
    fn default() -> Self {
        Controller::RiskBounded { weights: LqrWeights::default(), risk: RiskSettings::default() }
    }
}

impl Controller {
    /// Which controller this is.
    pub fn kind(&self) -> ControllerKind {
        match self {
            Controller::Paper { .. } => ControllerKind::Paper,
            Controller::RiskBounded { .. } => ControllerKind::RiskBounded,
        }
    }

    /// The stable name, as the command line's `--controller` spells it.
    pub fn name(&self) -> &'static str {
        self.kind().name()
    }

    /// The controller of that kind with default settings.
    pub fn of_kind(kind: ControllerKind) -> Self {
        match kind {
            ControllerKind::Paper => Controller::Paper { weights: LqrWeights::default() },
            ControllerKind::RiskBounded => Controller::default(),
        }
    }

    /// The controller of that name with default settings: `paper` or `risk-bounded`.
    pub fn named(name: &str) -> Option<Self> {
        ControllerKind::parse(name).map(Self::of_kind)
    }

    /// The settings the risk figures are computed with: this controller's, or the defaults
    /// under the paper's controller (which has none of its own).
    pub fn risk_settings(&self) -> RiskSettings {
        match self {
            Controller::Paper { .. } => RiskSettings::default(),
            Controller::RiskBounded { risk, .. } => *risk,
        }
    }

    /// The rate this controller advises, held in the envelope.
    pub fn advise(&self, inputs: &ControlInputs, envelope: &Envelope) -> ControlAdvice {
        match self {
            Controller::Paper { weights } => paper_lqg(inputs, *weights, envelope),
            Controller::RiskBounded { weights, risk } => risk_bounded_lqg(inputs, *weights, risk, envelope),
        }
    }
}
