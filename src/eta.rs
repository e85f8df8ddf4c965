//! The dual variable `eta` of the KL bound `KL(p_new || p_old) <= epsilon`.
//!
//! The KL of the backward-pass solution falls as `eta` grows (a large `eta` returns the old
//! controller). The search works in log space:
//! 1. the positive-definiteness boundary: the smallest `eta` for which every `Q_uu` is PD
//!    (try `ETA_MIN`, grow by 10 until PD, then bisect the boundary to 1 %);
//! 2. if the KL there is already within `1.1 epsilon`, return it (the bound is not active);
//! 3. otherwise bracket between that boundary and `ETA_MAX` with geometric means until
//!    `|KL - epsilon| <= 0.1 epsilon`.

use crate::controller::LinearGaussian;
use crate::error::{CoreError, Result};
use crate::kl::kl_divergence;
use crate::lqr::{backward_with, KlTerms};
use crate::model::LocalModel;

pub const ETA_MIN: f64 = 1e-8;
pub const ETA_MAX: f64 = 1e16;
/// Relative tolerance on the KL bound.
pub const KL_TOLERANCE: f64 = 0.1;
const MAX_BISECTIONS: usize = 200;
/// A KL this small is numerically the old controller (at ETA_MAX the backward pass returns it
/// up to rounding, amplified by ill-conditioned covariances): a bound below it is met there.
pub const KL_NOISE: f64 = 1e-6;

/// A KL-bounded update: the controller, its `eta`, and its KL from the old controller.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    pub controller: LinearGaussian,
    pub eta: f64,
    pub kl: f64,
}

/// The smallest `eta` (to 1 %) for which the backward pass succeeds, with its controller.
///
/// # Errors
/// `NotPositiveDefinite` when even `ETA_MAX` fails.
pub fn pd_boundary(model: &LocalModel, prev: &LinearGaussian) -> Result<(f64, LinearGaussian)> {
    model.check_controller("prev", prev)?;
    pd_boundary_with(model, &KlTerms::of(prev))
}

fn pd_boundary_with(model: &LocalModel, kl: &[KlTerms]) -> Result<(f64, LinearGaussian)> {
    let backward = |eta: f64| backward_with(model, kl, eta);
    let mut eta = ETA_MIN;
    let mut last_failure = None;
    loop {
        match backward(eta) {
            Ok(controller) => {
                let Some(mut lo): Option<f64> = last_failure else {
                    return Ok((eta, controller));
                };
                let (mut hi, mut best) = (eta, controller);
                while hi / lo >= 1.01 {
                    let mid = (lo * hi).sqrt();
                    match backward(mid) {
                        Ok(c) => (hi, best) = (mid, c),
                        Err(CoreError::NotPositiveDefinite { .. }) => lo = mid,
                        Err(e) => return Err(e),
                    }
                }
                return Ok((hi, best));
            }
            Err(err @ CoreError::NotPositiveDefinite { .. }) => {
                if eta >= ETA_MAX {
                    return Err(err);
                }
                last_failure = Some(eta);
                eta = (eta * 10.0).min(ETA_MAX);
            }
            Err(e) => return Err(e),
        }
    }
}

/// Solves `min E[l] s.t. KL(p_new || p_old) <= epsilon` for the maximum-entropy controller.
///
/// # Errors
/// `Invalid` for a non-positive `epsilon`, `NotPositiveDefinite` when no `eta` up to
/// `ETA_MAX` gives a PD `Q_uu`, `EtaSearch` when even `ETA_MAX` violates the bound.
pub fn solve_eta(model: &LocalModel, prev: &LinearGaussian, epsilon: f64) -> Result<Solution> {
    model.check_controller("prev", prev)?;
    solve_eta_with(model, prev, &KlTerms::of(prev), epsilon)
}

/// [`solve_eta`] with `prev`'s terms computed once by the caller (the line search solves
/// several bounds from one old controller); `prev` must match the model.
///
/// # Errors
/// As [`solve_eta`].
pub fn solve_eta_with(
    model: &LocalModel,
    prev: &LinearGaussian,
    kl_terms: &[KlTerms],
    epsilon: f64,
) -> Result<Solution> {
    if !(epsilon.is_finite() && epsilon > 0.0) {
        return Err(crate::error::invalid("epsilon", format!("expected a positive finite number, got {epsilon}")));
    }
    let backward = |eta: f64| backward_with(model, kl_terms, eta);
    let (eta_pd, controller) = pd_boundary_with(model, kl_terms)?;
    let kl = kl_divergence(&controller, prev, model)?;
    if kl <= (1.0 + KL_TOLERANCE) * epsilon {
        return Ok(Solution { controller, eta: eta_pd, kl });
    }
    let top = backward(ETA_MAX)?;
    let kl_top = kl_divergence(&top, prev, model)?;
    if kl_top > (1.0 + KL_TOLERANCE) * epsilon && kl_top > KL_NOISE {
        return Err(CoreError::EtaSearch {
            message: format!("KL = {kl_top:.3e} > epsilon = {epsilon:.3e} even at eta = {ETA_MAX:.0e}"),
        });
    }
    if kl_top > (1.0 + KL_TOLERANCE) * epsilon {
        return Ok(Solution { controller: top, eta: ETA_MAX, kl: kl_top });
    }
    let (mut lo, mut hi) = (eta_pd, ETA_MAX);
    let mut feasible = Solution { controller: top, eta: ETA_MAX, kl: kl_top };
    for _ in 0..MAX_BISECTIONS {
        if hi / lo < 1.0 + 1e-9 {
            break;
        }
        let eta = (lo * hi).sqrt();
        let controller = match backward(eta) {
            Ok(c) => c,
            Err(CoreError::NotPositiveDefinite { .. }) => {
                lo = eta;
                continue;
            }
            Err(e) => return Err(e),
        };
        let kl = kl_divergence(&controller, prev, model)?;
        if (kl - epsilon).abs() <= KL_TOLERANCE * epsilon {
            return Ok(Solution { controller, eta, kl });
        }
        if kl > epsilon {
            lo = eta;
        } else {
            hi = eta;
            feasible = Solution { controller, eta, kl };
        }
    }
    Ok(feasible)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    fn kinematic_model(n: usize, target: f64) -> LocalModel {
        let mut f = DMatrix::zeros(n, 2 * n);
        f.view_mut((0, n), (n, n)).fill_with_identity();
        LocalModel {
            dyn_matrix: vec![f],
            dyn_offset: vec![DVector::zeros(n)],
            dyn_cov: vec![DMatrix::zeros(n, n)],
            cost_zz: vec![DMatrix::zeros(2 * n, 2 * n)],
            cost_z: vec![DVector::zeros(2 * n)],
            final_xx: DMatrix::identity(n, n) * 2.0,
            final_x: DVector::from_element(n, -2.0 * target),
            x0_mean: DVector::zeros(n),
            x0_cov: DMatrix::zeros(n, n),
        }
    }

    #[test]
    fn kl_meets_the_bound_when_active() {
        let model = kinematic_model(3, 50.0);
        let prev = LinearGaussian::initial(1, 3, &DVector::zeros(3), 1.0).unwrap();
        for epsilon in [0.1, 1.0, 30.0] {
            let sol = solve_eta(&model, &prev, epsilon).unwrap();
            assert!((sol.kl - epsilon).abs() <= 0.1 * epsilon, "eps {epsilon}: kl {}", sol.kl);
        }
    }

    #[test]
    fn inactive_bound_returns_the_pd_boundary() {
        let model = kinematic_model(2, 1e-3);
        let prev = LinearGaussian::initial(1, 2, &DVector::zeros(2), 1.0).unwrap();
        let sol = solve_eta(&model, &prev, 1e6).unwrap();
        assert_eq!(sol.eta, ETA_MIN);
        assert!(sol.kl <= 1.1e6);
    }

    #[test]
    fn pd_boundary_is_found_to_one_percent() {
        // Final cost -x^2 with x1 = u: Q_uu = -2/eta + 1 is PD for eta > 2.
        let mut model = kinematic_model(1, 0.0);
        model.final_xx = DMatrix::from_element(1, 1, -2.0);
        let prev = LinearGaussian::initial(1, 1, &DVector::zeros(1), 1.0).unwrap();
        let (eta, _) = pd_boundary(&model, &prev).unwrap();
        assert!(eta > 2.0 && eta < 2.0 * 1.0101, "eta {eta}");
    }
}
