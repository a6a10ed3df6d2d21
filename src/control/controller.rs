//! The controller abstraction: which controller turns the fitted model and the state estimate
//! into a rate. The engine asks [`Controller::advise`] and never branches on the kind itself;
//! the kind and its settings are recorded with every recommendation.
//!
//! Today there is one controller, the paper's LQG ([`super::paper_lqg`]). A second one joins
//! as another variant with its own settings; the wire format keeps its historical field names
//! (`lqg`, `forecast.lqg`) whichever controller is configured.

use serde::Serialize;

use super::{ControlAdvice, ControlInputs, Envelope, LqrWeights, paper_lqg};

/// A configured controller.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "name", rename_all = "kebab-case")]
pub enum Controller {
    /// The paper's LQG: LQR over the hold interval on the Kalman estimate, capped and guarded.
    Paper {
        /// The LQR's weights.
        weights: LqrWeights,
    },
}

impl Default for Controller {
    fn default() -> Self {
        Controller::Paper { weights: LqrWeights::default() }
    }
}

impl Controller {
    /// The stable name, as the command line's `--controller` spells it.
    pub fn name(&self) -> &'static str {
        match self {
            Controller::Paper { .. } => "paper",
        }
    }

    /// The rate this controller advises, held in the envelope.
    pub fn advise(&self, inputs: &ControlInputs, envelope: &Envelope) -> ControlAdvice {
        match self {
            Controller::Paper { weights } => paper_lqg(inputs, *weights, envelope),
        }
    }
}
