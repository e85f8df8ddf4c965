//! The KL-bounded step with the mean commands kept inside their allowed box at each step.
//!
//! The box of a mean command from the state `x` is `bound_margin` inside the configured
//! `bounds`, intersected with the safety envelope's box at `x` (its `max_step` and
//! `max_distance` too). A joint driven to its limit stops answering, and the regressions then
//! see no effect of it: in physics mode 2 of 20 task-model runs used to stall at 184 mm.
//!
//! A learner without feedback (`Config::feedback`) then keeps the step's commands along the
//! model's mean trajectory as open-loop offsets, and its KL is that of the open-loop controller.

use nalgebra::DVector;

use super::config::Config;
use crate::controller::LinearGaussian;
use crate::error::Result;
use crate::eta::{EtaSearch, Solution};
use crate::kl::{kl_divergence, state_marginals};
use crate::model::LocalModel;

/// The eta searches of one step from one model and old controller: the free one, and one per
/// set of penalties met so far (in the order applied), each on its penalised model.
pub(super) struct Searches<'a> {
    pub free: EtaSearch<'a>,
    penalised: Vec<(Penalties, EtaSearch<'a>)>,
}

/// Penalised mean commands `(t, i, bound)`: step `t`, joint `i`, pinned at `bound`.
type Penalties = Vec<(usize, usize, f64)>;

impl<'a> Searches<'a> {
    pub fn new(free: EtaSearch<'a>) -> Self {
        Self { free, penalised: Vec::new() }
    }
}

/// An active set of stiff quadratic penalties pins the joints that the free step drives out of
/// their box (so the other joints re-optimise with them held), re-solved up to three times; a
/// last small excess is removed by shifting `k_t`, and the KL is that of the result.
/// `searches` holds the model and the old controller, and what earlier bounds on them
/// computed.
///
/// # Errors
/// From the eta search.
pub(super) fn solve_within_bounds(config: &Config, searches: &mut Searches, epsilon: f64) -> Result<Solution> {
    let sol = solve_in_box(config, searches, epsilon)?;
    if config.keeps_feedback() {
        return Ok(sol);
    }
    let model = searches.free.model();
    let controller = open_loop(model, sol.controller)?;
    let kl = kl_divergence(&controller, searches.free.prev(), model)?;
    Ok(Solution { controller, eta: sol.eta, kl })
}

/// The controller's commands along the model's mean trajectory as open-loop offsets: `k_t +
/// K_t mu_t`, no gains. Under the model its mean trajectory is the same.
///
/// # Errors
/// From the state marginals (a controller that does not match the model).
pub(super) fn open_loop(model: &LocalModel, mut controller: LinearGaussian) -> Result<LinearGaussian> {
    let marginals = state_marginals(model, &controller)?;
    for (t, (mean, _)) in marginals.iter().take(controller.gains.len()).enumerate() {
        let folded = &controller.gains[t] * mean;
        controller.offsets[t] += folded;
        controller.gains[t].fill(0.0);
    }
    Ok(controller)
}

/// [`solve_within_bounds`] before any open-loop projection.
fn solve_in_box(config: &Config, searches: &mut Searches, epsilon: f64) -> Result<Solution> {
    let free = searches.free.solve(epsilon)?;
    let Searches { free: search, penalised: known } = searches;
    let (model, prev, kl_terms) = (search.model(), search.prev(), search.kl_terms());
    if config.bounds.is_none() && config.envelope.is_none() {
        return Ok(free);
    }
    let n = model.state_dim();
    // Stiff relative to the model's own curvature, so a pinned joint barely moves.
    let scale = model.cost_zz.iter().map(|c| c.amax()).fold(model.final_xx.amax(), f64::max).max(1e-12);
    let stiffness = 1e4 * scale;
    let mut penalised = model.clone();
    let mut applied = Vec::new();
    let mut sol = free.clone();
    let mut pinned = false;
    for _ in 0..3 {
        let violations = violations(config, &penalised, &sol.controller);
        if violations.is_empty() {
            break;
        }
        for &(t, i, bound) in &violations {
            penalised.cost_zz[t][(n + i, n + i)] += stiffness;
            penalised.cost_z[t][n + i] -= stiffness * bound;
        }
        // The same penalties give the same model: its search (and what it knows) serves again.
        applied.extend(violations);
        let index = match known.iter().position(|(key, _)| *key == applied) {
            Some(index) => index,
            None => {
                known.push((applied.clone(), EtaSearch::owning(penalised.clone(), prev, kl_terms)?));
                known.len() - 1
            }
        };
        sol = known[index].1.solve(epsilon)?;
        pinned = true;
    }
    let mut controller = sol.controller;
    if pinned {
        // The penalties are a device for the mean; exploring with their curvature would
        // collapse the covariance along the pinned joints (and the runs stall), so the
        // exploration stays that of the free step.
        controller.cov = free.controller.cov;
        controller.sqrt_cov = free.controller.sqrt_cov;
        controller.precision = free.controller.precision;
        controller.log_det_cov = free.controller.log_det_cov;
    }
    let shifted = shift_inside(config, model, &mut controller);
    // The KL depends on the dynamics and the controllers only, not on the penalties.
    let kl = if shifted || pinned { kl_divergence(&controller, prev, model)? } else { sol.kl };
    Ok(Solution { controller, eta: sol.eta, kl })
}

/// The allowed box `(low_i, high_i)` of a mean command from the state `x`: `bounds` less the
/// margin, intersected with the envelope's box at `x` (less the margin where it has room).
/// Where the two do not meet, the envelope's box wins: it is the safety constraint.
fn command_box(config: &Config, x: &[f64]) -> Vec<(f64, f64)> {
    let m = config.u0.len();
    let margins: Vec<f64> = config.action_units().iter().map(|u| config.bound_margin * u).collect();
    let mut boxes: Vec<(f64, f64)> = match &config.bounds {
        Some((low, high)) => (0..m).map(|i| (low[i] + margins[i], high[i] - margins[i])).collect(),
        None => vec![(f64::NEG_INFINITY, f64::INFINITY); m],
    };
    let allowed = config.envelope.as_ref().and_then(|e| e.allowed(x).ok());
    if let Some(allowed) = allowed {
        for (i, (lo, hi)) in allowed.into_iter().enumerate() {
            let margin = margins[i];
            if lo > hi {
                continue; // no safe command from x at all: act() will refuse it
            }
            let (lo_in, hi_in) = if hi - lo > 2.0 * margin { (lo + margin, hi - margin) } else { (lo, hi) };
            let (b_lo, b_hi) = (boxes[i].0.max(lo_in), boxes[i].1.min(hi_in));
            boxes[i] = if b_lo <= b_hi { (b_lo, b_hi) } else { (lo_in, hi_in) };
        }
    }
    boxes
}

/// `(t, i, bound)` for every mean command along the model's mean trajectory outside its box.
fn violations(config: &Config, model: &LocalModel, controller: &LinearGaussian) -> Penalties {
    let mut found = Vec::new();
    follow_mean(model, controller, |t, x, u| {
        for (i, (ui, (lo, hi))) in u.iter().zip(command_box(config, x)).enumerate() {
            if *ui < lo {
                found.push((t, i, lo));
            } else if *ui > hi {
                found.push((t, i, hi));
            }
        }
    });
    found
}

/// Shifts `k_t` so that the mean commands lie in their boxes; whether anything moved.
fn shift_inside(config: &Config, model: &LocalModel, controller: &mut LinearGaussian) -> bool {
    let moves = follow_mean(model, controller, |_, x, u| {
        for (ui, (lo, hi)) in u.iter_mut().zip(command_box(config, x)) {
            *ui = ui.max(lo).min(hi); // (no clamp: it panics on an inverted box)
        }
    });
    for &(t, i, delta) in &moves {
        controller.offsets[t][i] += delta;
    }
    !moves.is_empty()
}

/// Follows the model's mean trajectory under `controller`: at each step the mean command `u_t`
/// from the mean state `x_t` goes to `adjust(t, x_t, u_t)`, which may move it, and the
/// trajectory continues from the moved command. Returns the moves `(t, i, delta)`.
fn follow_mean(
    model: &LocalModel,
    controller: &LinearGaussian,
    mut adjust: impl FnMut(usize, &[f64], &mut [f64]),
) -> Vec<(usize, usize, f64)> {
    let m = controller.action_dim();
    let n = model.state_dim();
    let mut mean = model.x0_mean.clone();
    let mut u = vec![0.0; m];
    let mut moves = Vec::new();
    for t in 0..controller.horizon() {
        controller.act_into(t, mean.as_slice(), None, &mut u);
        let before = u.clone();
        adjust(t, mean.as_slice(), &mut u);
        moves.extend((0..m).filter(|&i| u[i] != before[i]).map(|i| (t, i, u[i] - before[i])));
        // F_t [x; u] + f_t: the model's mean next state.
        let f = &model.dyn_matrix[t];
        mean = f.columns(0, n) * &mean + f.columns(n, m) * DVector::from_column_slice(&u) + &model.dyn_offset[t];
    }
    moves
}
