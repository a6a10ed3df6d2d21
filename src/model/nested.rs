//! The posterior of the whole fit, with its ridge kept straight (`risk-aware.md` R8).
//!
//! Given `gamma` and `sigma`, MSG's likelihood is exactly normal in `(G_b, beta)`: the mean of
//! every reading is linear in them, so the negative log-likelihood is
//! `c(gamma) + k ln sigma + S(G_b, beta) / (2 sigma^2)` with `S` quadratic
//! ([`super::fit`]'s sums). A window that says little about `G_b` and `beta` apart (24 h at one
//! rate and feed) pins them to a straight line in those two, which is a curved ridge in their
//! logs; a normal in the four log-parameters fitted at the mode follows the ridge's tangent and
//! soon reaches forecasts the data rule out (measured on stable windows: P(BG < 70) 0.5-4% where
//! the exact posterior gives under 0.001%; `tests/engine/stable_windows.rs`).
//!
//! So the posterior is kept nested: over `(ln gamma, ln sigma)` a product Gauss-Hermite rule
//! (9 x 5 nodes) placed on their normal marginal from the observed information, widened by
//! [`NODE_WIDEN`], each node weighted by the ratio of the posterior's marginal density there to
//! that normal's (an importance correction, so the rule follows a skewed marginal); at each
//! node `(G_b, beta)` is normal in its own, linear coordinates, at the conditional mode of the
//! likelihood times the prior (the prior, normal in the logs, taken to second order at that
//! mode), and the marginal density is the Laplace value of that conditional, exact for the
//! likelihood's part. A forecast's mean is linear in `(G_b, beta)` given `gamma`, so the
//! chance at each node is one normal probability ([`crate::control::joint`]).

use super::fit::{Sums, sum_of_squares, sums_at};
use super::{EventGrid, Params, Prior};

/// The node rule's spread over the normal marginal of `(ln gamma, ln sigma)`: the nodes are
/// placed on it widened by this factor, so that a marginal a little wider or skewed is still
/// covered (the weights correct for the widening).
pub const NODE_WIDEN: f64 = 1.3;

/// Nodes along `ln gamma` and `ln sigma`.
const GAMMA_NODES: usize = 9;
const SIGMA_NODES: usize = 5;

/// One node of the nested posterior.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NestedNode {
    /// `gamma` (per h) at the node.
    pub gamma_per_h: f64,
    /// `sigma` (mg/dL) at the node.
    pub sigma_mg_dl: f64,
    /// The log of the rule's weight times the inverse of the normal density it was placed on.
    pub ln_rule: f64,
    /// The log of the posterior's marginal density of `(ln gamma, ln sigma)` at the node, up to
    /// a constant: `weight ∝ exp(ln_rule + ln_density)` (tempered: `ln_density / T`).
    pub ln_density: f64,
    /// The conditional mean of `(G_b, beta)`.
    pub mean: [f64; 2],
    /// Their conditional covariance.
    pub covariance: [[f64; 2]; 2],
}

/// The whole fit's posterior as nodes over `(ln gamma, ln sigma)`.
#[derive(Debug, Clone, PartialEq)]
pub struct NestedPosterior {
    /// The nodes, every one with a finite density.
    pub nodes: Vec<NestedNode>,
}

impl NestedPosterior {
    /// The nodes' weights at temper `t` (1: the posterior; 2: its variance doubled, as the
    /// surprise asks): `exp(ln_rule + ln_density / t)`, normalised to sum to 1.
    pub fn weights(&self, temper: f64) -> Vec<f64> {
        let t = temper.max(1e-6);
        let logs: Vec<f64> = self.nodes.iter().map(|n| n.ln_rule + n.ln_density / t).collect();
        let top = logs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let raw: Vec<f64> = logs.iter().map(|l| (l - top).exp()).collect();
        let total: f64 = raw.iter().sum();
        raw.iter().map(|w| w / total).collect()
    }
}

/// The probabilists' Gauss-Hermite rule of `n` nodes for `E[f(xi)]`, `xi ~ N(0, 1)`: points and
/// weights summing to 1 (Golub-Welsch: the eigenvalues of the Jacobi matrix, the weights the
/// squared first components of its eigenvectors), in increasing order.
pub fn gauss_hermite_rule(n: usize) -> Vec<(f64, f64)> {
    let mut j = nalgebra::DMatrix::<f64>::zeros(n, n);
    for k in 1..n {
        let b = (k as f64).sqrt();
        j[(k - 1, k)] = b;
        j[(k, k - 1)] = b;
    }
    let eig = j.symmetric_eigen();
    let mut rule: Vec<(f64, f64)> = (0..n).map(|i| (eig.eigenvalues[i], eig.eigenvectors[(0, i)].powi(2))).collect();
    rule.sort_by(|a, b| a.0.total_cmp(&b.0));
    let total: f64 = rule.iter().map(|r| r.1).sum();
    rule.iter().map(|&(x, w)| (x, w / total)).collect()
}

/// A Gauss-Hermite rule: `(point, weight)` pairs.
type Rule = Vec<(f64, f64)>;

fn rules() -> &'static (Rule, Rule) {
    static RULES: std::sync::OnceLock<(Rule, Rule)> = std::sync::OnceLock::new();
    RULES.get_or_init(|| (gauss_hermite_rule(GAMMA_NODES), gauss_hermite_rule(SIGMA_NODES)))
}

/// The nested posterior of the fit `params` of `grid`, with `prior` (none: flat in the logs),
/// its nodes placed on the `(ln gamma, ln sigma)` block of `covariance` (the observed
/// information's inverse, [`super::posterior_covariance`]). `None` when a node's conditional
/// has no mode (without a prior, along a ridge the data leave open) or the block is not a
/// covariance.
pub fn nested_posterior(
    grid: &EventGrid,
    params: &Params,
    prior: Option<&Prior>,
    covariance: &nalgebra::Matrix4<f64>,
) -> Option<NestedPosterior> {
    let w2 = NODE_WIDEN * NODE_WIDEN;
    let (c11, c12, c22) = (covariance[(1, 1)] * w2, covariance[(1, 3)] * w2, covariance[(3, 3)] * w2);
    if !(c11 > 0.0 && c22 > 0.0 && c12.is_finite()) {
        return None;
    }
    let l11 = c11.sqrt();
    let l21 = c12 / l11;
    let l22 = (c22 - l21 * l21).max(1e-6 * c22).sqrt();
    let (g0, s0) = (params.gamma_per_h.ln(), params.sigma_mg_dl.ln());
    let (gamma_rule, sigma_rule) = rules();
    let mut nodes = Vec::with_capacity(GAMMA_NODES * SIGMA_NODES);
    for &(vg, wg) in gamma_rule {
        let ln_gamma = g0 + l11 * vg;
        let gamma = ln_gamma.exp();
        let sums = sums_at(grid, gamma);
        let mut start = [params.basal_glucose_mg_dl, params.beta_mg_dl_per_u];
        for &(vs, ws) in sigma_rule {
            let ln_sigma = s0 + l21 * vg + l22 * vs;
            let conditional = conditional_mode(&sums, ln_gamma, ln_sigma, prior, start)?;
            start = conditional.mode;
            let [[h11, h12], [_, h22]] = conditional.hessian;
            let det = h11 * h22 - h12 * h12;
            let ln_density = -(sums.half_ln_2pi_w + sums.k * ln_sigma + conditional.objective + 0.5 * det.ln());
            let ln_rule = wg.ln() + ws.ln() + 0.5 * (vg * vg + vs * vs);
            if !ln_density.is_finite() {
                return None;
            }
            nodes.push(NestedNode {
                gamma_per_h: gamma,
                sigma_mg_dl: ln_sigma.exp(),
                ln_rule,
                ln_density,
                mean: conditional.mode,
                covariance: [[h22 / det, -h12 / det], [-h12 / det, h11 / det]],
            });
        }
    }
    Some(NestedPosterior { nodes })
}

/// The conditional mode of `(G_b, beta)` at one node, the objective there and its Hessian.
struct Conditional {
    mode: [f64; 2],
    objective: f64,
    hessian: [[f64; 2]; 2],
}

/// Newton's method on `h(y) = S(y) / (2 sigma^2) + prior(ln y) + ln y_1 + ln y_2` over
/// `y = (G_b, beta) > 0` (the last two terms: the density of the logs in linear coordinates),
/// each step halved until it lowers `h` and keeps `y` positive. `None` when no mode with a
/// positive-definite curvature is reached.
fn conditional_mode(
    sums: &Sums,
    ln_gamma: f64,
    ln_sigma: f64,
    prior: Option<&Prior>,
    start: [f64; 2],
) -> Option<Conditional> {
    const MAX_STEPS: usize = 40;
    let e = (-2.0 * ln_sigma).exp();
    let [m11, m12, m22] = sums.m;
    let objective = |y: [f64; 2]| -> f64 {
        if !(y[0] > 0.0 && y[1] > 0.0) {
            return f64::INFINITY;
        }
        let (u1, u2) = (y[0].ln(), y[1].ln());
        0.5 * e * sum_of_squares(sums, y[0], y[1])
            + prior.map_or(0.0, |p| p.neg_log_density(&[u1, ln_gamma, u2, ln_sigma]))
            + u1
            + u2
    };
    // The gradient, the Hessian, and its Gauss-Newton part (the likelihood's, plus the prior's
    // curvature in the logs carried to the linear coordinates), which is positive definite.
    // Where the data leave a direction to a wide prior, the prior in linear coordinates is not
    // log-concave (a log-normal with a log-sd above 1), so the full Hessian may not be: Newton
    // steps and the covariance then use the Gauss-Newton one.
    let derivatives = |y: [f64; 2]| -> ([f64; 2], [[f64; 2]; 2], [[f64; 2]; 2]) {
        let mut g = [
            e * (m11 * y[0] + m12 * y[1] - sums.b[0]) + 1.0 / y[0],
            e * (m12 * y[0] + m22 * y[1] - sums.b[1]) + 1.0 / y[1],
        ];
        let mut gn = [[e * m11, e * m12], [e * m12, e * m22]];
        let mut h = [[gn[0][0] - 1.0 / (y[0] * y[0]), gn[0][1]], [gn[1][0], gn[1][1] - 1.0 / (y[1] * y[1])]];
        if let Some(p) = prior {
            let (mean, precision) = (p.mean(), p.precision());
            let x = [y[0].ln(), ln_gamma, y[1].ln(), ln_sigma];
            // The prior's gradient and Hessian in the logs at coordinates 0 (G_b) and 2 (beta),
            // carried to the linear coordinates.
            let at = [0, 2];
            let gl: [f64; 2] = at.map(|i| (0..4).map(|j| precision[i][j] * (x[j] - mean[j])).sum::<f64>());
            for a in 0..2 {
                g[a] += gl[a] / y[a];
                for b in 0..2 {
                    let c = precision[at[a]][at[b]] / (y[a] * y[b]);
                    h[a][b] += c;
                    gn[a][b] += c;
                }
                h[a][a] -= gl[a] / (y[a] * y[a]);
            }
        }
        (g, h, gn)
    };
    let positive = |h: &[[f64; 2]; 2]| h[0][0] > 0.0 && h[0][0] * h[1][1] - h[0][1] * h[0][1] > 0.0;
    let mut y = start;
    if !objective(y).is_finite() {
        y = [100.0, 10.0];
    }
    let mut f = objective(y);
    for _ in 0..MAX_STEPS {
        let (g, h, gn) = derivatives(y);
        let m = if positive(&h) { h } else { gn };
        let det = m[0][0] * m[1][1] - m[0][1] * m[0][1];
        if det.is_nan() || det <= 0.0 {
            break;
        }
        let step = [(m[1][1] * g[0] - m[0][1] * g[1]) / det, (m[0][0] * g[1] - m[0][1] * g[0]) / det];
        let mut t = 1.0;
        let mut moved = false;
        while t > 1e-10 {
            let candidate = [y[0] - t * step[0], y[1] - t * step[1]];
            let fc = objective(candidate);
            if fc < f {
                let change = ((candidate[0] - y[0]) / y[0]).abs().max(((candidate[1] - y[1]) / y[1]).abs());
                y = candidate;
                f = fc;
                moved = change > 1e-10;
                break;
            }
            t *= 0.5;
        }
        if !moved {
            break;
        }
    }
    let (_, h, gn) = derivatives(y);
    let hessian = if positive(&h) { h } else { gn };
    (positive(&hessian) && f.is_finite()).then_some(Conditional { mode: y, objective: f, hessian })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Observation, PatientData, StepFunction};

    #[test]
    fn the_rule_integrates_polynomials_of_a_normal() {
        for n in [5, 9] {
            let rule = gauss_hermite_rule(n);
            let moment = |k: i32| rule.iter().map(|&(x, w)| w * x.powi(k)).sum::<f64>();
            assert!((moment(0) - 1.0).abs() < 1e-12 && moment(1).abs() < 1e-12);
            assert!((moment(2) - 1.0).abs() < 1e-10 && (moment(4) - 3.0).abs() < 1e-9, "{n}");
        }
    }

    /// At a node without a prior, the conditional mode solves `(M y - b) / sigma^2 + 1 / y = 0`
    /// (the least squares plus the Jacobian of the logs), and lies near the least-squares
    /// solution when the data say much.
    #[test]
    fn without_a_prior_a_node_is_the_least_squares_solution_with_the_jacobian() {
        let grid = EventGrid::new(&PatientData {
            glucose: (0..=24)
                .map(|k| Observation { t_h: k as f64, glucose_mg_dl: 150.0 + 30.0 * ((k as f64) / 3.0).sin() })
                .collect(),
            insulin_u_per_h: StepFunction { initial: 2.0, changes: vec![(6.0, 5.0), (14.0, 1.0)] },
            nutrition_mg_dl_per_h: StepFunction::constant(40.0),
        });
        let sums = sums_at(&grid, 1.0);
        let c = conditional_mode(&sums, 0.0, 10f64.ln(), None, [150.0, 10.0]).unwrap();
        let [m11, m12, m22] = sums.m;
        let e = 0.01;
        let y = c.mode;
        let g = [
            e * (m11 * y[0] + m12 * y[1] - sums.b[0]) + 1.0 / y[0],
            e * (m12 * y[0] + m22 * y[1] - sums.b[1]) + 1.0 / y[1],
        ];
        assert!(g[0].abs() < 1e-6 && g[1].abs() < 1e-6, "{g:?} at {y:?}");
        let det = m11 * m22 - m12 * m12;
        let ls = [(m22 * sums.b[0] - m12 * sums.b[1]) / det, (m11 * sums.b[1] - m12 * sums.b[0]) / det];
        assert!((y[0] - ls[0]).abs() < 0.05 * ls[0] && (y[1] - ls[1]).abs() < 0.2 * ls[1], "{y:?} {ls:?}");
        // The Hessian is M / sigma^2 up to the Jacobian terms.
        assert!((c.hessian[0][1] - m12 / 100.0).abs() < 1e-9 * m12.abs().max(1.0));
    }
}
