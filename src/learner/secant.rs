//! Secant steps of the "task" model: after an accepted step, the model of the last fit is
//! corrected along the move just made and proposes the next step, evaluated by one noise-free
//! rollout instead of a new batch.
//!
//! Far from the target the Jacobian of the tool points changes little over a step that the
//! nonlinearity of the arm still cuts short, so the step's own rollout is worth most of a new
//! batch: Broyden's rank-one update `G += (dp - G dx) dx' / |dx|^2` makes the model exact
//! along the move (the new reference's tool points and states), and the rest of it is the
//! batch's. The same update corrects each step's dynamics. The learner keeps taking such steps
//! while each one shrinks the distance to at most [`SECANT_SHRINK`] of the last; the first one
//! that does not ends the run of secant steps, and the next iteration samples a batch.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::config::{Config, TaskConfig};
use super::task::Reference;
use crate::controller::LinearGaussian;
use crate::model::LocalModel;
use crate::regression::task_step_cost;
use crate::serialize;

/// A secant step is followed by another while it brings the distance to at most this fraction
/// of the distance before it (measured on the iiwa, 20 seeds of S and R: 0.5 and 0.8 within a
/// few rollouts of each other; a step that shrinks it less is taken but ends the secant run).
pub const SECANT_SHRINK: f64 = 0.8;

/// On noisy measurements secant steps stop where the distance is within this many times the
/// tool points' noise about the batch's regression: there the differences of two measurements
/// are mostly noise.
pub const SECANT_NOISE_FLOOR: f64 = 10.0;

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
    /// to the rollout `to` of `after` (both noise-free), linearised at `to`; `None` when the
    /// move is too small to tell a direction.
    pub fn moved(
        &self,
        config: &Config,
        task: &TaskConfig,
        (from, before): (&Reference, &LinearGaussian),
        (to, after): (&Reference, &LinearGaussian),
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
        for (t, jacobian) in jacobians.iter_mut().enumerate() {
            // Dynamics x_{t+1} = F z_t + f, corrected along the move and through `to`, in the
            // columns the fit kept: a start that differs between the two rollouts (the arm
            // staying where it was) must not gain an influence the batch did not give it.
            let (z_from, z_to) = (joint(from, before, t), joint(to, after, t));
            let f_mat = &mut model.dyn_matrix[t];
            let kept = |j: usize| f_mat.column(j).iter().any(|v| *v != 0.0);
            let dz = DVector::from_fn(z_to.len(), |j, _| if kept(j) { z_to[j] - z_from[j] } else { 0.0 });
            let dy = state(to, t + 1) - state(from, t + 1);
            broyden(f_mat, &dz, &dy)?;
            model.dyn_offset[t] = state(to, t + 1) - &*f_mat * &z_to;
            // The tool points at step t + 1, and their cost linearised at `to`.
            let dx = state(to, t + 1) - state(from, t + 1);
            let dp = points(to, t + 1) - points(from, t + 1);
            broyden(jacobian, &dx, &dp)?;
            let (hessian, linear) =
                task_step_cost(jacobian, &state(to, t + 1), &points(to, t + 1), &target, task.v, task.alpha);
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
