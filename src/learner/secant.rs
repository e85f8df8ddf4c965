//! Secant steps of the "task" model: after an accepted step, the model of the last fit is
//! corrected along the move just made and proposes the next step, evaluated by one noise-free
//! rollout instead of a new batch.
//!
//! Far from the target the Jacobian of the tool points changes little over a step that the
//! nonlinearity of the arm still cuts short, so the step's own rollout is worth most of a new
//! batch: Broyden's rank-one update `G += (dp - G dx) dx' / |dx|^2` makes the model exact
//! along the move (the new reference's tool points and states), and the rest of it is the
//! batch's. The same update corrects each step's dynamics. A step that is not kept (its
//! rollout is no better) has still measured the arm along its move: the model learns that move,
//! stays linearised where the arm is, and the step is retried at [`SECANT_RETRY`] of the bound.
//! A step falls short when it is not kept or shrinks the distance by less than
//! [`SECANT_SHRINK`]; the learner keeps taking secant steps through [`SECANT_SHORTFALLS`]
//! shortfalls in a row (a rejection only right after a step that did not fall short), and then
//! the next iteration samples a batch.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::config::{Config, TaskConfig};
use super::task::Reference;
use crate::controller::LinearGaussian;
use crate::model::LocalModel;
use crate::regression::task_step_cost;
use crate::serialize;

/// A secant step falls short when it brings the distance to more than this fraction of the
/// distance before it (measured on the iiwa, 20 seeds of S and R: 0.5 and 0.8 within a few
/// rollouts of each other).
pub const SECANT_SHRINK: f64 = 0.8;

/// Secant steps in a row may fall short (be rejected, or shrink the distance by less than
/// [`SECANT_SHRINK`]) this many times before the next iteration samples a batch (measured on
/// the kinematic iiwa, seeds 0-199 of S, median (worst) rollouts: none 39 (52), one 33 (73),
/// two 33 (55); 199, 198 and 196 of 200 reached 0.1 mm, the misses held at a joint limit).
pub const SECANT_SHORTFALLS: usize = 2;

/// A rejected secant step is retried at this fraction of the bound, on the model corrected
/// along the rejected move (0.5 and 0.1 measured within a rollout of it).
pub const SECANT_RETRY: f64 = 0.25;

/// The model a secant step is solved on, and the tool points' Jacobians it was built from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct SecantModel {
    pub model: LocalModel,
    /// `(3P, n)` at each step `t = 1..T`.
    #[serde(with = "serialize::matrices")]
    pub jacobians: Vec<DMatrix<f64>>,
}

impl SecantModel {
    /// The model corrected along the move from the rollout `from` of the controller `before`
    /// to the rollout `to` of `after` (both noise-free), linearised at the `anchor` end;
    /// `None` when the move is too small to tell a direction.
    pub fn corrected(
        &self,
        config: &Config,
        task: &TaskConfig,
        (from, before): (&Reference, &LinearGaussian),
        (to, after): (&Reference, &LinearGaussian),
        anchor: Anchor,
    ) -> Option<Self> {
        let (n, horizon) = (config.x0.len(), config.horizon);
        let width = task.targets.len();
        let state = |r: &Reference, t: usize| DVector::from_column_slice(&r.states[t * n..(t + 1) * n]);
        let points = |r: &Reference, t: usize| DVector::from_column_slice(&r.points[t * width..(t + 1) * width]);
        let joint = |r: &Reference, c: &LinearGaussian, t: usize| {
            let x = state(r, t);
            let mut u = vec![0.0; c.action_dim()];
            c.act_into(t, x.as_slice(), None, &mut u);
            let mut z = x.as_slice().to_vec();
            z.extend(u);
            DVector::from_vec(z)
        };
        let mut model = self.model.clone();
        let mut jacobians = self.jacobians.clone();
        let target = DVector::from_column_slice(&task.targets);
        let weights = config.cost_weights();
        for (t, jacobian) in jacobians.iter_mut().enumerate() {
            // Dynamics x_{t+1} = F z_t + f, corrected along the move and through the anchor, in the
            // columns the fit kept: a start that differs between the two rollouts (the arm
            // staying where it was) must not gain an influence the batch did not give it.
            let (z_from, z_to) = (joint(from, before, t), joint(to, after, t));
            let f_mat = &mut model.dyn_matrix[t];
            let kept = |j: usize| f_mat.column(j).iter().any(|v| *v != 0.0);
            let dz = DVector::from_fn(z_to.len(), |j, _| if kept(j) { z_to[j] - z_from[j] } else { 0.0 });
            let dx = state(to, t + 1) - state(from, t + 1);
            broyden(f_mat, &dz, &dx)?;
            let (anchor, z_anchor) = match anchor {
                Anchor::From => (from, &z_from),
                Anchor::To => (to, &z_to),
            };
            model.dyn_offset[t] = state(anchor, t + 1) - &*f_mat * z_anchor;
            // The tool points at step t + 1, and their cost linearised at the anchor.
            let dp = points(to, t + 1) - points(from, t + 1);
            broyden(jacobian, &dx, &dp)?;
            let (hessian, linear) =
                task_step_cost(jacobian, &state(anchor, t + 1), &points(anchor, t + 1), &target, task.v, task.alpha);
            // Weighed as the fit's are (the objective over the horizon).
            let (hessian, linear) = (hessian * weights[t + 1], linear * weights[t + 1]);
            if t + 1 == horizon {
                model.final_xx = hessian;
                model.final_x = linear;
            } else {
                model.cost_zz[t + 1].view_mut((0, 0), (n, n)).copy_from(&hessian);
                model.cost_z[t + 1].rows_mut(0, n).copy_from(&linear);
            }
        }
        let finite = model.values().chain(jacobians.iter().flat_map(|j| j.iter().copied())).all(f64::is_finite);
        finite.then_some(Self { model, jacobians })
    }
}

/// The next secant step: the corrected model it is solved on, its epsilon, and the steps in a
/// row before it that fell short.
pub(super) struct NextSecant {
    pub model: SecantModel,
    pub epsilon: f64,
    pub shortfalls: usize,
}

/// After an accepted move `from` (the rollout it started at and its controller) `to` (the kept
/// reference and the controller after the exploration's reset): the next secant step on
/// `source` corrected along the move, at the current bound `epsilon`, or `None` to end the
/// secant steps. `prior`: the shortfalls in a row before the move when it was a secant step
/// (`None` after a batch's line search). A secant step that shrinks the distance by less than
/// [`SECANT_SHRINK`] falls short; after [`SECANT_SHORTFALLS`] in a row they end.
pub(super) fn after_move(
    config: &Config,
    task: &TaskConfig,
    source: &SecantModel,
    prior: Option<usize>,
    from: (&Reference, &LinearGaussian),
    to: (&Reference, &LinearGaussian),
    epsilon: f64,
) -> Option<NextSecant> {
    let (before, after) = (from.0.final_distance(task), to.0.final_distance(task));
    let short = prior.is_some() && after > SECANT_SHRINK * before;
    let shortfalls = if short { prior.unwrap_or(0) + 1 } else { 0 };
    // Noisy measurements too: where the noise dominates, the steps fall short and end here
    // (the regression's residual, mostly the arm's curvature at the batch's scale, is no floor
    // for them).
    if shortfalls > SECANT_SHORTFALLS {
        return None;
    }
    source.corrected(config, task, from, to, Anchor::To).map(|model| NextSecant { model, epsilon, shortfalls })
}

/// After a rejected secant step `tried` (its rollout and controller) from `current` (where the
/// arm still is): the model learns the move, stays where the arm is, and the step is retried
/// once at [`SECANT_RETRY`] of the bound; not after another shortfall (`shortfalls > 0`: the
/// model has then misled twice in a row), which ends the secant steps (`None`).
pub(super) fn after_rejection(
    config: &Config,
    task: &TaskConfig,
    source: &SecantModel,
    shortfalls: usize,
    current: (&Reference, &LinearGaussian),
    tried: (&Reference, &LinearGaussian),
    epsilon: f64,
) -> Option<NextSecant> {
    if shortfalls > 0 {
        return None;
    }
    source.corrected(config, task, current, tried, Anchor::From).map(|model| NextSecant {
        model,
        epsilon: SECANT_RETRY * epsilon,
        shortfalls: 1,
    })
}

/// Which end of a move the corrected model is linearised at.
#[derive(Clone, Copy)]
pub(super) enum Anchor {
    /// Where the move started: a tried move that was not kept (the arm stays there).
    From,
    /// Where the move ended: a kept move.
    To,
}

/// `a += (dy - a dx) dx' / |dx|^2`, in place; `None` for no move (below 1e-12 in every
/// coordinate: the states' rounding at the iiwa's scale of degrees).
fn broyden(a: &mut DMatrix<f64>, dx: &DVector<f64>, dy: &DVector<f64>) -> Option<()> {
    let size = dx.amax();
    if size.is_nan() || size <= 1e-12 {
        return None;
    }
    let miss = dy - &*a * dx;
    *a += miss * dx.transpose() / dx.norm_squared();
    Some(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A model of `x1 = F (x0, u) + f` with tool points `p1 = J x1` on two joints, one step.
    fn two_joint_case() -> (Config, TaskConfig, SecantModel) {
        let mut config = Config::new(DVector::zeros(2), crate::regression::CostModel::Task);
        config.horizon = 1;
        let task = TaskConfig::new(vec![300.0, 400.0, 0.0]);
        let f_mat = DMatrix::from_row_slice(2, 4, &[0.0, 0.0, 1.0, 0.1, 0.0, 0.0, -0.2, 0.9]);
        let zeros = |r, c| DMatrix::zeros(r, c);
        let model = LocalModel {
            dyn_matrix: vec![f_mat],
            dyn_offset: vec![DVector::zeros(2)],
            dyn_cov: vec![zeros(2, 2)],
            cost_zz: vec![zeros(4, 4)],
            cost_z: vec![DVector::zeros(4)],
            final_xx: zeros(2, 2),
            final_x: DVector::zeros(2),
            x0_mean: DVector::zeros(2),
            x0_cov: zeros(2, 2),
        };
        let jacobian = DMatrix::from_row_slice(3, 2, &[8.0, -1.0, 2.0, 7.0, 0.0, 0.0]);
        (config, task, SecantModel { model, jacobians: vec![jacobian] })
    }

    fn rollout(x1: [f64; 2], p1: [f64; 3], u: [f64; 2]) -> (Reference, LinearGaussian) {
        let reference = Reference { states: vec![0.0, 0.0, x1[0], x1[1]], points: [[0.0; 3], p1].concat() };
        let controller = LinearGaussian::new(
            vec![DMatrix::zeros(2, 2)],
            vec![DVector::from_column_slice(&u)],
            vec![DMatrix::identity(2, 2)],
        )
        .unwrap();
        (reference, controller)
    }

    #[test]
    fn a_probe_corrects_the_model_like_a_move_but_stays_where_the_arm_is() {
        let (config, task, secant) = two_joint_case();
        let (from, before) = rollout([10.0, 20.0], [60.0, 150.0, 0.0], [10.0, 20.0]);
        let (to, after) = rollout([14.0, 21.0], [95.0, 165.0, 1.0], [13.0, 24.0]);
        let moved = secant.corrected(&config, &task, (&from, &before), (&to, &after), Anchor::To).unwrap();
        let probed = secant.corrected(&config, &task, (&from, &before), (&to, &after), Anchor::From).unwrap();
        assert_eq!(moved.jacobians, probed.jacobians);
        assert_eq!(moved.model.dyn_matrix, probed.model.dyn_matrix);
        // Exact along the move: the tool points' and the dynamics' differences.
        let jacobian = &probed.jacobians[0];
        let step = DVector::from_vec(vec![4.0, 1.0]);
        assert!((jacobian * &step - DVector::from_vec(vec![35.0, 15.0, 1.0])).amax() < 1e-9);
        let f_mat = &probed.model.dyn_matrix[0];
        let z = |x: [f64; 2], u: [f64; 2]| DVector::from_vec(vec![x[0], x[1], u[0], u[1]]);
        let (z_from, z_to) = (z([0.0, 0.0], [10.0, 20.0]), z([0.0, 0.0], [13.0, 24.0]));
        assert!((f_mat * (&z_to - &z_from) - &step).amax() < 1e-9);
        // Each passes through its own anchor, and linearises the cost there.
        let x1 = |v: [f64; 2]| DVector::from_vec(v.to_vec());
        assert!((f_mat * &z_to + &moved.model.dyn_offset[0] - x1([14.0, 21.0])).amax() < 1e-9);
        assert!((f_mat * &z_from + &probed.model.dyn_offset[0] - x1([10.0, 20.0])).amax() < 1e-9);
        let target = DVector::from_column_slice(&task.targets);
        let at = |x: [f64; 2], p: [f64; 3]| {
            task_step_cost(jacobian, &x1(x), &DVector::from_vec(p.to_vec()), &target, task.v, task.alpha)
        };
        assert_eq!((probed.model.final_xx.clone(), probed.model.final_x.clone()), at([10.0, 20.0], [60.0, 150.0, 0.0]));
        assert_eq!((moved.model.final_xx.clone(), moved.model.final_x.clone()), at([14.0, 21.0], [95.0, 165.0, 1.0]));
        assert_ne!(moved.model.final_x, probed.model.final_x);
    }

    #[test]
    fn broyden_makes_the_map_exact_along_the_move_and_keeps_it_across() {
        let mut a = DMatrix::from_row_slice(2, 3, &[1.0, 0.0, 2.0, 0.0, 1.0, -1.0]);
        let truth = DMatrix::from_row_slice(2, 3, &[1.5, 0.2, 2.0, -0.3, 1.0, -0.5]);
        let dx = DVector::from_vec(vec![0.3, -0.2, 0.5]);
        let before = a.clone();
        broyden(&mut a, &dx, &(&truth * &dx)).unwrap();
        assert!((&a * &dx - &truth * &dx).amax() < 1e-12);
        // Directions orthogonal to the move are mapped as before.
        let across = DVector::from_vec(vec![0.2, 0.3, 0.0]);
        assert!(across.dot(&dx).abs() < 1e-12);
        assert!((&a * &across - &before * &across).amax() < 1e-12);
        // No direction, no update.
        assert!(broyden(&mut a, &DVector::zeros(3), &DVector::zeros(2)).is_none());
    }
}
