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
//! (13 x 7 nodes, [`NestedRule`]) placed on a normal widened by [`NODE_WIDEN`], each node
//! weighted by the ratio of the posterior's density there to that normal's (an importance
//! correction, so the rule follows a skewed marginal). The normal is first the marginal from the
//! observed information; the nodes are then placed again on the moments they measure (their
//! Laplace weights), at most twice, while those are off by a fifth of a spread or a quarter in
//! a spread (an adaptive rule: at a fit on a bound, or where the ridge curves, the observed
//! information misplaces the marginal; one window's fit at a basal glucose of 40 mg/dL had its
//! weight on 3 of 9 nodes and a chance 21% over the exact one, 2% after). At each `(gamma,
//! sigma)` whose Laplace weight is not negligible ([`NEGLIGIBLE`]), `ln beta`'s conditional
//! density is taken on a fine grid (48 cells over its Laplace mode plus and minus 6 of its
//! spreads), `G_b` integrated at each cell by Laplace about its mode given `beta` (exact for the
//! likelihood's part, which is normal in `G_b`), and the cells are gathered into 12 bins: a bin
//! is one node, its mass the cells', `(G_b, beta)` normal over it in linear coordinates with the
//! cells' moments. A forecast's mean is linear in `(G_b, beta)` given `gamma`, so the chance at
//! each node is one normal probability ([`crate::control::joint`]), smooth in the rate.
//!
//! The rule's sizes were chosen on R8's check (`tests/engine/joint_spread.rs`, 1,000,000
//! reference draws): 9 x 5 nodes and 8 bins, placed once, left 2 of 94 cases outside the
//! tolerance; the bins' count moved the figures at high rates (0.220 against 0.200 exact with
//! 8, 0.201 with 12-16), the outer rule's those 4 h out (0.0101 against 0.0066 at 9 x 5, 0.0065
//! at 13 x 7).
//!
//! Measured, and why `ln beta` is not a normal at each node (the first version): where `beta`
//! is loosely known its conditional is skewed and wide (a spread of 0.9 in `ln beta` at one
//! `(gamma, sigma)`), and a normal in linear `beta` gave 0.006 where the exact posterior gives
//! 0.06; a Gauss-Hermite rule in `ln beta` has the density right but puts the chance's step
//! (a few mg/dL of forecast wide) between two nodes, so its figure jumps. The bins keep the
//! density's shape and a normal's smoothness (`tests/engine/joint_spread.rs`).

use super::fit::{Sums, sum_of_squares, sums_at};
use super::{EventGrid, Params, Prior};

/// The node rule's spread over the normal marginal of `(ln gamma, ln sigma)`: the nodes are
/// placed on it widened by this factor, so that a marginal a little wider or skewed is still
/// covered (the weights correct for the widening).
pub const NODE_WIDEN: f64 = 1.3;

/// The sizes of the nested posterior's rules. [`NestedRule::default`] is the one the service
/// uses; others are for measuring how the figures move with the rule (`tests/engine/joint_spread.rs`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NestedRule {
    /// Gauss-Hermite nodes along `ln gamma`.
    pub gamma_nodes: usize,
    /// Gauss-Hermite nodes along `ln sigma`.
    pub sigma_nodes: usize,
    /// The widening of the normal marginal the nodes are placed on ([`NODE_WIDEN`]).
    pub widen: f64,
    /// Cells along `ln beta` at each `(gamma, sigma)`, over its mode plus and minus `beta_span`
    /// of its conditional spread.
    pub beta_cells: usize,
    /// Bins the cells are gathered into (each bin a node); divides `beta_cells`.
    pub beta_bins: usize,
    /// The cells' span, in conditional spreads either side of the mode.
    pub beta_span: f64,
    /// At most this many times the nodes are placed again on the moments of `(ln gamma, ln
    /// sigma)` the last placement measured, while those are off its normal by more than
    /// [`PLACEMENT_SHIFT`] of a spread or [`PLACEMENT_SCALE`] in a spread (an adaptive rule: the
    /// observed information at the fit misplaces the marginal where the fit is at a bound or the
    /// ridge curves). 0: placed once, on the observed information.
    pub replacements: usize,
}

/// How far (in the measured spreads) the measured mean of `ln gamma` or `ln sigma` may be from
/// the placement's centre before the nodes are placed again.
pub const PLACEMENT_SHIFT: f64 = 0.2;
/// The log of the share of the largest node's Laplace-estimated weight below which a node of
/// `(gamma, sigma)` is left out (e^-40, about 4e-18; tempered fourfold, e^-10: nothing a figure can show).
pub const NEGLIGIBLE: f64 = 40.0;

/// The ratio of a measured spread to the placement's (unwidened) above which, or below whose
/// inverse, the nodes are placed again.
pub const PLACEMENT_SCALE: f64 = 1.25;

impl Default for NestedRule {
    fn default() -> Self {
        Self {
            gamma_nodes: 13,
            sigma_nodes: 7,
            widen: NODE_WIDEN,
            beta_cells: 48,
            beta_bins: 12,
            beta_span: 6.0,
            replacements: 2,
        }
    }
}

/// One node of the nested posterior.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NestedNode {
    /// `gamma` (per h) at the node.
    pub gamma_per_h: f64,
    /// `sigma` (mg/dL) at the node.
    pub sigma_mg_dl: f64,
    /// The log of the `(gamma, sigma)` rule's weight times the inverse of the normal density it
    /// was placed on.
    pub ln_rule: f64,
    /// The log of the posterior's mass of the node's `ln beta` bin at its `(ln gamma, ln sigma)`,
    /// up to a constant: `weight ∝ exp(ln_rule + ln_density)` (tempered: `ln_density / T`).
    pub ln_density: f64,
    /// The mean of `(G_b, beta)` over the bin.
    pub mean: [f64; 2],
    /// Their covariance over the bin.
    pub covariance: [[f64; 2]; 2],
}

/// The whole fit's posterior as nodes over `(ln gamma, ln sigma)` and bins of `ln beta`.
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

/// The default rule's Gauss-Hermite rules, built once.
fn default_rules() -> &'static (Rule, Rule) {
    static RULES: std::sync::OnceLock<(Rule, Rule)> = std::sync::OnceLock::new();
    RULES.get_or_init(|| {
        let r = NestedRule::default();
        (gauss_hermite_rule(r.gamma_nodes), gauss_hermite_rule(r.sigma_nodes))
    })
}

/// The nested posterior of the fit `params` of `grid`, with `prior` (none: not built),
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
    nested_posterior_with(grid, params, prior, covariance, &NestedRule::default())
}

/// [`nested_posterior`] with the rule `rule`.
pub fn nested_posterior_with(
    grid: &EventGrid,
    params: &Params,
    prior: Option<&Prior>,
    covariance: &nalgebra::Matrix4<f64>,
    rule: &NestedRule,
) -> Option<NestedPosterior> {
    // Without a prior the exact posterior need not be proper (see [`Node`]): not built, and the
    // whole fit falls back to its normal approximation.
    prior?;
    if rule.beta_bins == 0
        || !rule.beta_cells.is_multiple_of(rule.beta_bins)
        || rule.gamma_nodes == 0
        || rule.sigma_nodes == 0
    {
        return None;
    }
    let block = [covariance[(1, 1)], covariance[(1, 3)], covariance[(3, 3)]];
    if !(block[0] > 0.0 && block[2] > 0.0 && block[1].is_finite()) {
        return None;
    }
    let mut placement = Placement { centre: [params.gamma_per_h.ln(), params.sigma_mg_dl.ln()], covariance: block };
    let mut screened = screen(grid, params, prior, &placement, rule)?;
    for _ in 0..rule.replacements {
        let Some(next) = placement.measured(&screened) else { break };
        // A placement whose nodes fail keeps the last one's.
        match screen(grid, params, prior, &next, rule) {
            Some(better) => {
                screened = better;
                placement = next;
            }
            None => break,
        }
    }
    let nodes = bins(&screened, prior, rule)?;
    Some(NestedPosterior { nodes })
}

/// The normal over `(ln gamma, ln sigma)` the nodes are placed on (before the rule's widening):
/// its centre and covariance `[var ln gamma, cov, var ln sigma]`.
#[derive(Debug, Clone, Copy)]
struct Placement {
    centre: [f64; 2],
    covariance: [f64; 3],
}

impl Placement {
    /// The posterior's moments of `(ln gamma, ln sigma)` over the screened nodes (their Laplace
    /// weights), as a placement, when they
    /// are off this one by more than [`PLACEMENT_SHIFT`] or [`PLACEMENT_SCALE`]; `None` when it
    /// fits. Each spread moves at most twofold at a time, and the correlation is kept within
    /// 0.95, so that a placement whose weight fell on one node is narrowed, not collapsed.
    fn measured(&self, screened: &[Screened]) -> Option<Self> {
        let top = screened.iter().map(|n| n.laplace).fold(f64::NEG_INFINITY, f64::max);
        let raw: Vec<f64> = screened.iter().map(|n| (n.laplace - top).exp()).collect();
        let total: f64 = raw.iter().sum();
        let (mut m, mut second) = ([0.0f64; 2], [0.0f64; 3]);
        for (n, w) in screened.iter().zip(&raw) {
            let (w, x) = (w / total, [n.ln_gamma, n.ln_sigma]);
            m[0] += w * x[0];
            m[1] += w * x[1];
            second[0] += w * x[0] * x[0];
            second[1] += w * x[0] * x[1];
            second[2] += w * x[1] * x[1];
        }
        let var = [second[0] - m[0] * m[0], second[2] - m[1] * m[1]];
        let old_sd = [self.covariance[0].sqrt(), self.covariance[2].sqrt()];
        let sd: [f64; 2] = std::array::from_fn(|i| var[i].max(0.0).sqrt().clamp(0.5 * old_sd[i], 2.0 * old_sd[i]));
        if !(m.iter().chain(&sd).all(|v| v.is_finite())) {
            return None;
        }
        let shifted = (0..2).any(|i| (m[i] - self.centre[i]).abs() > PLACEMENT_SHIFT * sd[i]);
        let scaled = (0..2).any(|i| !(1.0 / PLACEMENT_SCALE..=PLACEMENT_SCALE).contains(&(sd[i] / old_sd[i])));
        if !(shifted || scaled) {
            return None;
        }
        let raw = var[0].max(0.0).sqrt() * var[1].max(0.0).sqrt();
        let rho = if raw > 0.0 { ((second[1] - m[0] * m[1]) / raw).clamp(-0.95, 0.95) } else { 0.0 };
        Some(Self { centre: m, covariance: [sd[0] * sd[0], rho * sd[0] * sd[1], sd[1] * sd[1]] })
    }
}

/// One node of `(gamma, sigma)` of a placement, screened: its conditional mode of `(G_b,
/// beta)` and the Laplace estimate of its log-weight.
struct Screened {
    sums: std::rc::Rc<Sums>,
    ln_gamma: f64,
    ln_sigma: f64,
    /// The rule's log-weight over the placement's density ([`NestedNode::ln_rule`]).
    outer: f64,
    /// The likelihood's constant at the node.
    constant: f64,
    conditional: Conditional,
    /// `outer` plus the Laplace estimate of the log-mass of `(G_b, beta)` at the node.
    laplace: f64,
}

/// The `(gamma, sigma)` nodes of `rule` placed on `placement` (widened by the rule's
/// `widen`), each with its conditional mode and Laplace weight (cheap: no bins of `ln beta`).
/// `None` when a node's conditional has no mode.
fn screen(
    grid: &EventGrid,
    params: &Params,
    prior: Option<&Prior>,
    placement: &Placement,
    rule: &NestedRule,
) -> Option<Vec<Screened>> {
    let w2 = rule.widen * rule.widen;
    let [c11, c12, c22] = placement.covariance.map(|c| c * w2);
    let l11 = c11.sqrt();
    let l21 = c12 / l11;
    let l22 = (c22 - l21 * l21).max(1e-6 * c22).sqrt();
    let [g0, s0] = placement.centre;
    let built;
    let (gamma_rule, sigma_rule) = if (rule.gamma_nodes, rule.sigma_nodes)
        == (NestedRule::default().gamma_nodes, NestedRule::default().sigma_nodes)
    {
        let r = default_rules();
        (&r.0, &r.1)
    } else {
        built = (gauss_hermite_rule(rule.gamma_nodes), gauss_hermite_rule(rule.sigma_nodes));
        (&built.0, &built.1)
    };
    let mut screened = Vec::with_capacity(rule.gamma_nodes * rule.sigma_nodes);
    for &(vg, wg) in gamma_rule {
        let ln_gamma = g0 + l11 * vg;
        let sums = std::rc::Rc::new(sums_at(grid, ln_gamma.exp()));
        let mut start = [params.basal_glucose_mg_dl, params.beta_mg_dl_per_u];
        for &(vs, ws) in sigma_rule {
            let ln_sigma = s0 + l21 * vg + l22 * vs;
            let node = Node { sums: &sums, e: (-2.0 * ln_sigma).exp(), ln_gamma, ln_sigma, prior, rule };
            let conditional = node.mode(start)?;
            start = conditional.mode;
            // The rule's weight over the density of the normal it was placed on; that normal's
            // constant (its determinant) varies between placements, so it is kept.
            let outer = wg.ln() + ws.ln() + 0.5 * (vg * vg + vs * vs) + (l11 * l22).ln();
            let constant = sums.half_ln_2pi_w + sums.k * ln_sigma;
            let [[h11, h12], [_, h22]] = conditional.hessian;
            let laplace = -node.objective(conditional.mode) - 0.5 * (h11 * h22 - h12 * h12).ln() - constant + outer;
            screened.push(Screened {
                sums: std::rc::Rc::clone(&sums),
                ln_gamma,
                ln_sigma,
                outer,
                constant,
                conditional,
                laplace,
            });
        }
    }
    Some(screened)
}

/// The nodes of the screened placement: the bins of `ln beta` at every `(gamma, sigma)` whose
/// Laplace weight is within [`NEGLIGIBLE`] of the largest, the rest carrying no weight. `None`
/// when a bin's density is not finite or no node is left.
fn bins(screened: &[Screened], prior: Option<&Prior>, rule: &NestedRule) -> Option<Vec<NestedNode>> {
    let top = screened.iter().map(|n| n.laplace).fold(f64::NEG_INFINITY, f64::max);
    let mut nodes = Vec::with_capacity(screened.len() * rule.beta_bins);
    for s in screened.iter().filter(|s| s.laplace >= top - NEGLIGIBLE) {
        let node = Node {
            sums: &s.sums,
            e: (-2.0 * s.ln_sigma).exp(),
            ln_gamma: s.ln_gamma,
            ln_sigma: s.ln_sigma,
            prior,
            rule,
        };
        for bin in node.beta_bins(&s.conditional)? {
            nodes.push(NestedNode {
                gamma_per_h: s.ln_gamma.exp(),
                sigma_mg_dl: s.ln_sigma.exp(),
                ln_rule: s.outer,
                ln_density: bin.ln_mass - s.constant,
                mean: bin.mean,
                covariance: bin.covariance,
            });
        }
    }
    (!nodes.is_empty()).then_some(nodes)
}

/// The normal approximation of `(G_b, beta)` given `gamma` and `sigma` under the fit's
/// likelihood and `prior`, in linear coordinates: its mean (the conditional mode, Newton from
/// `start`) and covariance (the inverse curvature there). `None` without a mode. A proposal
/// for importance sampling over the exact posterior (`tests/engine/joint_spread.rs`).
pub fn conditional_normal(
    grid: &EventGrid,
    gamma_per_h: f64,
    sigma_mg_dl: f64,
    prior: Option<&Prior>,
    start: [f64; 2],
) -> Option<([f64; 2], [[f64; 2]; 2])> {
    let sums = sums_at(grid, gamma_per_h);
    let ln_sigma = sigma_mg_dl.ln();
    let rule = NestedRule::default();
    let node =
        Node { sums: &sums, e: (-2.0 * ln_sigma).exp(), ln_gamma: gamma_per_h.ln(), ln_sigma, prior, rule: &rule };
    let c = node.mode(start)?;
    let [[h11, h12], [_, h22]] = c.hessian;
    let det = h11 * h22 - h12 * h12;
    Some((c.mode, [[h22 / det, -h12 / det], [-h12 / det, h11 / det]]))
}

/// One bin of `ln beta` at a node: the log of its mass (up to the node's likelihood constant)
/// and the moments of `(G_b, beta)` over it.
#[derive(Debug, Clone, Copy)]
struct Bin {
    ln_mass: f64,
    mean: [f64; 2],
    covariance: [[f64; 2]; 2],
}

/// The conditional mode of `(G_b, beta)` at one node and the objective's Hessian there.
struct Conditional {
    mode: [f64; 2],
    hessian: [[f64; 2]; 2],
}

/// One node `(gamma, sigma)`: the objective `h(y) = S(y) / (2 sigma^2) + prior(ln y) + ln y_1 +
/// ln y_2` over `y = (G_b, beta) > 0` (the last two terms: the density of the logs in linear
/// coordinates), `e = 1 / sigma^2`. Without a prior, `h(y) = S(y) / (2 sigma^2)`, flat in linear
/// `(G_b, beta)`; but [`nested_posterior`] is not built without a prior, because neither flat
/// measure gives a posterior to trust. Flat in the logs, the density `L / (G_b beta)` has
/// infinite mass at `G_b -> 0` (measured: a maximum-likelihood fit at a basal glucose of 125
/// mg/dL got 70% of its nodes' weight at 1e-5 mg/dL, and P(BG < 80 before the check) 0.49 at no
/// insulin for a BG of 106 rising); flat in linear coordinates, a window whose insulin barely
/// moved BG leaves a ridge of nearly equal likelihood down to `G_b -> 0` (a BG rising to 450
/// mg/dL got `risk_at_zero_insulin`).
struct Node<'a> {
    sums: &'a Sums,
    e: f64,
    ln_gamma: f64,
    ln_sigma: f64,
    prior: Option<&'a Prior>,
    rule: &'a NestedRule,
}

impl Node<'_> {
    const MAX_STEPS: usize = 40;

    fn objective(&self, y: [f64; 2]) -> f64 {
        if !(y[0] > 0.0 && y[1] > 0.0) {
            return f64::INFINITY;
        }
        let likelihood = 0.5 * self.e * sum_of_squares(self.sums, y[0], y[1]);
        match self.prior {
            Some(p) => {
                let (u1, u2) = (y[0].ln(), y[1].ln());
                likelihood + p.neg_log_density(&[u1, self.ln_gamma, u2, self.ln_sigma]) + u1 + u2
            }
            // Flat in linear `(G_b, beta)` (see [`Node`]).
            None => likelihood,
        }
    }

    /// The gradient, the Hessian, and its Gauss-Newton part (the likelihood's, plus the prior's
    /// curvature in the logs carried to the linear coordinates), which is positive definite.
    /// Where the data leave a direction to a wide prior, the prior in linear coordinates is not
    /// log-concave (a log-normal with a log-sd above 1), so the full Hessian may not be: Newton
    /// steps and the covariance then use the Gauss-Newton one.
    fn derivatives(&self, y: [f64; 2]) -> ([f64; 2], [[f64; 2]; 2], [[f64; 2]; 2]) {
        let (e, sums) = (self.e, self.sums);
        let [m11, m12, m22] = sums.m;
        // The Jacobian of the logs, with a prior (over the logs) only.
        let jacobian = if self.prior.is_some() { 1.0 } else { 0.0 };
        let mut g = [
            e * (m11 * y[0] + m12 * y[1] - sums.b[0]) + jacobian / y[0],
            e * (m12 * y[0] + m22 * y[1] - sums.b[1]) + jacobian / y[1],
        ];
        let mut gn = [[e * m11, e * m12], [e * m12, e * m22]];
        let mut h = [[gn[0][0] - jacobian / (y[0] * y[0]), gn[0][1]], [gn[1][0], gn[1][1] - jacobian / (y[1] * y[1])]];
        if let Some(p) = self.prior {
            let (mean, precision) = (p.mean(), p.precision());
            let x = [y[0].ln(), self.ln_gamma, y[1].ln(), self.ln_sigma];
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
    }

    /// Newton's method from `start`, each step halved until it lowers `h` and keeps `y`
    /// positive. `None` when no mode with a positive-definite curvature is reached.
    fn mode(&self, start: [f64; 2]) -> Option<Conditional> {
        let positive = |h: &[[f64; 2]; 2]| h[0][0] > 0.0 && h[0][0] * h[1][1] - h[0][1] * h[0][1] > 0.0;
        let mut y = start;
        if !self.objective(y).is_finite() {
            y = [100.0, 10.0];
        }
        let mut f = self.objective(y);
        for _ in 0..Self::MAX_STEPS {
            let (g, h, gn) = self.derivatives(y);
            let m = if positive(&h) { h } else { gn };
            let det = m[0][0] * m[1][1] - m[0][1] * m[0][1];
            if det.is_nan() || det <= 0.0 {
                break;
            }
            let step = [(m[1][1] * g[0] - m[0][1] * g[1]) / det, (m[0][0] * g[1] - m[0][1] * g[0]) / det];
            // Converged: no step could move `y` by more than the stopping rule below allows.
            if (step[0] / y[0]).abs().max((step[1] / y[1]).abs()) <= 1e-10
                || 0.5 * (g[0] * step[0] + g[1] * step[1]) <= 4.0 * f64::EPSILON * f.abs()
            {
                break;
            }
            let mut t = 1.0;
            let mut moved = false;
            while t > 1e-10 {
                let candidate = [y[0] - t * step[0], y[1] - t * step[1]];
                let fc = self.objective(candidate);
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
        let (_, h, gn) = self.derivatives(y);
        let hessian = if positive(&h) { h } else { gn };
        (positive(&hessian) && f.is_finite()).then_some(Conditional { mode: y, hessian })
    }

    /// `ln beta`'s density at this node on a fine grid of cells (midpoint rule, `G_b` by Laplace
    /// given `beta`) over its Laplace mode plus and minus the rule's `beta_span` spreads,
    /// gathered into the rule's `beta_bins` bins: each bin's mass and the moments of `(G_b, beta)` over it, to be a
    /// normal in linear coordinates (so that within a bin the chance is smooth in the rate,
    /// while the bins follow a skewed density). Bins of no mass are left out. `None` when a
    /// cell's density is not finite.
    fn beta_bins(&self, conditional: &Conditional) -> Option<Vec<Bin>> {
        let [[h11, h12], [_, h22]] = conditional.hessian;
        let det = h11 * h22 - h12 * h12;
        // G_b's regression on beta at the mode (the guess for G_b given beta), and ln beta's
        // mode and spread by Laplace along its own density (the normal in linear coordinates
        // misplaces it where beta is loosely known), else the normal's.
        let slope = -h12 / h11;
        let b_mode = conditional.mode[1];
        let guess = |beta: f64| conditional.mode[0] + slope * (beta - b_mode);
        let sd_linear = (h11 / det).sqrt() / b_mode;
        let (u0, sd) = self.ln_beta_laplace(b_mode.ln(), sd_linear, guess).unwrap_or((b_mode.ln(), sd_linear));
        let NestedRule { beta_cells, beta_bins, beta_span, .. } = *self.rule;
        let width = 2.0 * beta_span * sd / beta_cells as f64;
        let mut g_prev = guess(u0.exp());
        let mut cells = Vec::with_capacity(beta_cells);
        for c in 0..beta_cells {
            let ln_beta = u0 - beta_span * sd + (c as f64 + 0.5) * width;
            let beta = ln_beta.exp();
            // No mode of G_b at this beta (the data and prior leave it open, far out on the
            // ridge): the cell carries no weight.
            let Some((g_b, objective, h_gg)) = self.mode_given_beta(beta, g_prev) else { continue };
            g_prev = g_b;
            let ln_p = -(objective + 0.5 * (h_gg / std::f64::consts::TAU).ln()) + ln_beta + width.ln();
            if !ln_p.is_finite() {
                return None;
            }
            cells.push((c / (beta_cells / beta_bins), ln_p, g_b, beta, 1.0 / h_gg));
        }
        let top = cells.iter().map(|c| c.1).fold(f64::NEG_INFINITY, f64::max);
        let mut bins = Vec::with_capacity(beta_bins);
        for bin in 0..beta_bins {
            // [mass, E G, E beta, E G^2, E G beta, E beta^2, E var(G | beta)], unnormalised.
            let mut m = [0.0f64; 7];
            for &(_, ln_p, g, beta, v) in cells.iter().filter(|c| c.0 == bin) {
                let p = (ln_p - top).exp();
                for (acc, x) in m.iter_mut().zip([1.0, g, beta, g * g, g * beta, beta * beta, v]) {
                    *acc += p * x;
                }
            }
            if m[0].is_nan() || m[0] <= 1e-14 {
                continue;
            }
            let [_, eg, eb, egg, egb, ebb, ev] = m.map(|x| x / m[0]);
            bins.push(Bin {
                ln_mass: top + m[0].ln(),
                mean: [eg, eb],
                covariance: [[(egg - eg * eg).max(0.0) + ev, egb - eg * eb], [egb - eg * eb, (ebb - eb * eb).max(0.0)]],
            });
        }
        Some(bins)
    }

    /// The log-density of `ln beta` at this node up to a constant, `-(h(G*, beta) + ln h_GG / 2)
    /// + ln beta` (`G_b` integrated by Laplace about its mode `G*` given `beta`).
    fn ln_beta_density(&self, ln_beta: f64, guess: f64) -> Option<f64> {
        let (_, objective, h_gg) = self.mode_given_beta(ln_beta.exp(), guess)?;
        Some(-(objective + 0.5 * h_gg.ln()) + ln_beta)
    }

    /// The mode of `ln beta`'s density at this node and the spread its curvature there gives:
    /// Newton's method from `u`, the derivatives by central differences with a step a fifth of
    /// `sd` (the spread first guessed). `None` when the density is not concave where it is met.
    fn ln_beta_laplace(&self, mut u: f64, sd: f64, guess: impl Fn(f64) -> f64) -> Option<(f64, f64)> {
        let h = 0.2 * sd.clamp(1e-4, 1.0);
        let density = |x: f64| self.ln_beta_density(x, guess(x.exp()));
        for _ in 0..12 {
            let (lm, l0, lp) = (density(u - h)?, density(u)?, density(u + h)?);
            let curvature = -(lp - 2.0 * l0 + lm) / (h * h);
            if !(curvature > 0.0 && curvature.is_finite()) {
                return None;
            }
            let step = ((lp - lm) / (2.0 * h) / curvature).clamp(-3.0 * sd, 3.0 * sd);
            u += step;
            if step.abs() < 0.01 * h {
                return Some((u, curvature.sqrt().recip()));
            }
        }
        None
    }

    /// The mode of `G_b` given `beta` (Newton from `guess`, as [`Self::mode`]), the objective
    /// there and its curvature in `G_b` (the Gauss-Newton one where the full one is not
    /// positive). `None` when none is reached. The steps use the objective's part that varies
    /// with `G_b` alone (the likelihood's quadratic, the prior's terms in `ln G_b`), its
    /// derivatives written out: this is the nested posterior's inner loop.
    fn mode_given_beta(&self, beta: f64, guess: f64) -> Option<(f64, f64, f64)> {
        let (e, [m11, m12, _], b0) = (self.e, self.sums.m, self.sums.b[0]);
        let linear = m12 * beta - b0;
        // The prior in ln G_b given the other three: 0.5 p00 (u - mu0)^2 + r (u - mu0).
        let (p00, mu0, r) = self.prior.map_or((0.0, 0.0, 0.0), |p| {
            let (mean, precision) = (p.mean(), p.precision());
            let x = [0.0, self.ln_gamma, beta.ln(), self.ln_sigma];
            (precision[0][0], mean[0], (1..4).map(|j| precision[0][j] * (x[j] - mean[j])).sum())
        });
        let jacobian = if self.prior.is_some() { 1.0 } else { 0.0 };
        let part = |g: f64| {
            let u = g.ln();
            0.5 * e * g * (m11 * g + 2.0 * linear) + (0.5 * p00 * (u - mu0) + r) * (u - mu0) + jacobian * u
        };
        // The gradient and the curvature (full where positive, else Gauss-Newton).
        let derivatives = |g: f64| {
            let gl = p00 * (g.ln() - mu0) + r;
            let gradient = e * (m11 * g + linear) + (jacobian + gl) / g;
            let full = e * m11 + (p00 - jacobian - gl) / (g * g);
            (gradient, if full > 0.0 { full } else { e * m11 + p00 / (g * g) })
        };
        let mut g = if guess > 0.0 { guess } else { 100.0 };
        let mut f = part(g);
        if !f.is_finite() {
            return None;
        }
        for _ in 0..Self::MAX_STEPS {
            let (gradient, curvature) = derivatives(g);
            let step = gradient / curvature;
            // A Newton step this small is convergence: the line search below could only move
            // `g` by as little and stop (it halved such a step 34 times, a logarithm each).
            // So is one whose predicted decrease of `f` (half the Newton decrement) is within
            // rounding of `f`: no candidate could then be told lower.
            if !step.is_finite() || (step / g).abs() <= 1e-10 || 0.5 * gradient * step <= 4.0 * f64::EPSILON * f.abs() {
                break;
            }
            let mut t = 1.0;
            let mut moved = false;
            while t > 1e-10 {
                let candidate = g - t * step;
                let fc = if candidate > 0.0 { part(candidate) } else { f64::INFINITY };
                if fc < f {
                    moved = ((candidate - g) / g).abs() > 1e-10;
                    g = candidate;
                    f = fc;
                    break;
                }
                t *= 0.5;
            }
            if !moved {
                break;
            }
        }
        let c = derivatives(g).1;
        let objective = self.objective([g, beta]);
        (c > 0.0 && objective.is_finite()).then_some((g, objective, c))
    }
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

    /// 24 h of hourly readings swinging 30 mg/dL about 150 under three insulin rates: a window
    /// that tells `G_b` and `beta` apart.
    fn varied_window() -> EventGrid {
        EventGrid::new(&PatientData {
            glucose: (0..=24)
                .map(|k| Observation { t_h: k as f64, glucose_mg_dl: 150.0 + 30.0 * ((k as f64) / 3.0).sin() })
                .collect(),
            insulin_u_per_h: StepFunction { initial: 2.0, changes: vec![(6.0, 5.0), (14.0, 1.0)] },
            nutrition_mg_dl_per_h: StepFunction::constant(40.0),
        })
    }

    /// At a node without a prior, the posterior is flat in linear `(G_b, beta)`: the conditional
    /// mode solves `(M y - b) / sigma^2 = 0`, the least-squares solution.
    #[test]
    fn without_a_prior_a_node_is_the_least_squares_solution() {
        let grid = varied_window();
        let sums = sums_at(&grid, 1.0);
        let rule = NestedRule::default();
        let c = Node { sums: &sums, e: 0.01, ln_gamma: 0.0, ln_sigma: 10f64.ln(), prior: None, rule: &rule }
            .mode([150.0, 10.0])
            .unwrap();
        let [m11, m12, m22] = sums.m;
        let e = 0.01;
        let y = c.mode;
        let g = [e * (m11 * y[0] + m12 * y[1] - sums.b[0]), e * (m12 * y[0] + m22 * y[1] - sums.b[1])];
        assert!(g[0].abs() < 1e-6 && g[1].abs() < 1e-6, "{g:?} at {y:?}");
        let det = m11 * m22 - m12 * m12;
        let ls = [(m22 * sums.b[0] - m12 * sums.b[1]) / det, (m11 * sums.b[1] - m12 * sums.b[0]) / det];
        assert!((y[0] - ls[0]).abs() < 1e-6 * ls[0] && (y[1] - ls[1]).abs() < 1e-6 * ls[1], "{y:?} {ls:?}");
        // The Hessian is M / sigma^2.
        assert!((c.hessian[0][1] - m12 / 100.0).abs() < 1e-9 * m12.abs().max(1.0));
        assert!((c.hessian[0][0] - m11 / 100.0).abs() < 1e-9 * m11.abs().max(1.0));
    }

    /// The bins against a dense grid at one `(gamma, sigma)`: the mass and the mean and
    /// covariance of `(G_b, beta)` (measured: equal to 5-6 digits), by the midpoint rule on 600 x 600 cells of linear `(G_b,
    /// beta)` over `exp(-h)`, for a window that leaves beta loosely known (one rate all day)
    /// under a wide prior, where beta's conditional is skewed.
    #[test]
    fn the_bins_hold_the_conditional_mass_and_moments_of_a_dense_grid() {
        let grid = EventGrid::new(&PatientData {
            glucose: (0..=24)
                .map(|k| Observation { t_h: k as f64, glucose_mg_dl: 140.0 + 6.0 * ((k as f64) * 1.3).sin() })
                .collect(),
            insulin_u_per_h: StepFunction { initial: 3.0, changes: vec![(12.0, 3.5)] },
            nutrition_mg_dl_per_h: StepFunction::constant(40.0),
        });
        let mut covariance = [[0.0; 4]; 4];
        for (i, sd) in [0.5f64, 0.6, 1.0, 0.5].iter().enumerate() {
            covariance[i][i] = sd * sd;
        }
        let prior = Prior::new([130f64.ln(), 0.5f64.ln(), 10f64.ln(), 8f64.ln()], covariance).unwrap();
        let sums = sums_at(&grid, 1.5);
        let ln_sigma = 6f64.ln();
        let rule = NestedRule::default();
        let node = Node {
            sums: &sums,
            e: (-2.0 * ln_sigma).exp(),
            ln_gamma: 1.5f64.ln(),
            ln_sigma,
            prior: Some(&prior),
            rule: &rule,
        };
        let conditional = node.mode([130.0, 10.0]).unwrap();
        let bins = node.beta_bins(&conditional).unwrap();
        let top = bins.iter().map(|b| b.ln_mass).fold(f64::NEG_INFINITY, f64::max);
        let mut got = [0.0f64; 6];
        for b in &bins {
            let w = (b.ln_mass - top).exp();
            let [g, be] = b.mean;
            let c = b.covariance;
            for (acc, x) in got.iter_mut().zip([1.0, g, be, c[0][0] + g * g, c[0][1] + g * be, c[1][1] + be * be]) {
                *acc += w * x;
            }
        }
        let got_mass = top + got[0].ln();
        let got = got.map(|x| x / got[0]);
        // The dense grid, over the region the bins span (a box around it).
        let lo_b = bins.iter().map(|b| b.mean[1]).fold(f64::INFINITY, f64::min) * 0.3;
        let hi_b = bins.iter().map(|b| b.mean[1]).fold(0.0, f64::max) * 2.0;
        let (n, lo_g, hi_g) = (600, 60.0, 400.0);
        let (dg, db) = ((hi_g - lo_g) / n as f64, (hi_b - lo_b) / n as f64);
        let mut grid_h = Vec::with_capacity(n * n);
        for i in 0..n {
            for j in 0..n {
                let y = [lo_g + (i as f64 + 0.5) * dg, lo_b + (j as f64 + 0.5) * db];
                grid_h.push((y, node.objective(y)));
            }
        }
        let least = grid_h.iter().map(|c| c.1).fold(f64::INFINITY, f64::min);
        let mut want = [0.0f64; 6];
        for &(y, h) in &grid_h {
            let w = (least - h).exp() * dg * db;
            for (acc, x) in want.iter_mut().zip([1.0, y[0], y[1], y[0] * y[0], y[0] * y[1], y[1] * y[1]]) {
                *acc += w * x;
            }
        }
        let want_mass = -least + want[0].ln();
        let want = want.map(|x| x / want[0]);
        let sd = |m: &[f64; 6], i: usize, k: usize| (m[k] - m[i] * m[i]).sqrt();
        assert!((got_mass - want_mass).abs() < 1e-4, "ln mass {got_mass} against {want_mass}");
        assert!((got[1] - want[1]).abs() < 1e-4 * want[1], "mean G_b {} against {}", got[1], want[1]);
        assert!((got[2] - want[2]).abs() < 1e-4 * want[2], "mean beta {} against {}", got[2], want[2]);
        assert!((sd(&got, 2, 5) - sd(&want, 2, 5)).abs() < 1e-3 * sd(&want, 2, 5), "sd beta");
        assert!((sd(&got, 1, 3) - sd(&want, 1, 3)).abs() < 1e-3 * sd(&want, 1, 3), "sd G_b");
        let corr = |m: &[f64; 6]| (m[4] - m[1] * m[2]) / (sd(m, 1, 3) * sd(m, 2, 5));
        assert!((corr(&got) - corr(&want)).abs() < 1e-3, "correlation {} against {}", corr(&got), corr(&want));
        // beta is loosely known here, so the case is one the bins are for.
        assert!(sd(&want, 2, 5) > 0.3 * want[2], "beta's relative spread {}", sd(&want, 2, 5) / want[2]);
    }

    /// The adaptive placement: started from a normal of `(ln gamma, ln sigma)` three times too
    /// wide and off-centre, the nodes end where the posterior is (its moments of `ln gamma` and
    /// `ln sigma` as from the observed information, to a few hundredths); placed once, they
    /// do not.
    #[test]
    fn a_misplaced_rule_is_placed_again_on_the_posteriors_moments() {
        let grid = varied_window();
        let mut covariance = [[0.0; 4]; 4];
        for (i, sd) in [0.5f64, 0.6, 1.0, 0.5].iter().enumerate() {
            covariance[i][i] = sd * sd;
        }
        let prior = Prior::new([150f64.ln(), 0.5f64.ln(), 10f64.ln(), 8f64.ln()], covariance).unwrap();
        let settings = crate::model::FitSettings { prior: Some(prior), ..Default::default() };
        let fit = crate::model::fit(&grid, &settings).unwrap();
        let cov = crate::model::posterior_covariance(&grid, &fit.params, Some(&prior)).unwrap();
        let moments = |n: &NestedPosterior| {
            let w = n.weights(1.0);
            let mean = |f: &dyn Fn(&NestedNode) -> f64| n.nodes.iter().zip(&w).map(|(x, w)| w * f(x)).sum::<f64>();
            let (mg, ms) = (mean(&|x| x.gamma_per_h.ln()), mean(&|x| x.sigma_mg_dl.ln()));
            let sg = (mean(&|x| x.gamma_per_h.ln().powi(2)) - mg * mg).sqrt();
            [mg, ms, sg]
        };
        let good = moments(&nested_posterior(&grid, &fit.params, Some(&prior), &cov).unwrap());
        // Three times too wide in both, the centre moved by one true spread of ln gamma.
        let mut params = fit.params;
        params.gamma_per_h *= cov[(1, 1)].sqrt().exp();
        let wide = cov * 9.0;
        let adapted = moments(&nested_posterior(&grid, &params, Some(&prior), &wide).unwrap());
        let once = NestedRule { replacements: 0, ..NestedRule::default() };
        let placed_once = moments(&nested_posterior_with(&grid, &params, Some(&prior), &wide, &once).unwrap());
        let sd_g = cov[(1, 1)].sqrt();
        assert!((adapted[0] - good[0]).abs() < 0.05 * sd_g.max(0.1), "mean ln gamma {adapted:?} against {good:?}");
        assert!((adapted[1] - good[1]).abs() < 0.02, "mean ln sigma {adapted:?} against {good:?}");
        assert!((adapted[2] / good[2] - 1.0).abs() < 0.05, "sd ln gamma {adapted:?} against {good:?}");
        // Placed once, the rule's nodes are three times too far apart: the moments move more.
        let off = |m: [f64; 3]| (m[0] - good[0]).abs().max((m[2] / good[2] - 1.0).abs() * sd_g);
        assert!(off(placed_once) > 2.0 * off(adapted), "once {placed_once:?}, adapted {adapted:?}, good {good:?}");
    }
}
