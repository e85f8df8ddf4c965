//! The dual variable `eta` of the KL bound `KL(p_new || p_old) <= epsilon`.
//!
//! The KL of the backward-pass solution falls as `eta` grows (a large `eta` returns the old
//! controller). The search works in log space:
//! 1. the positive-definiteness boundary: the smallest `eta` for which every `Q_uu` is PD
//!    (try `ETA_MIN`, grow by 10 until PD, then bisect the boundary to 1 %);
//! 2. if the KL there is already within `1.1 epsilon`, return it (the bound is not active);
//! 3. otherwise bracket between that boundary and `ETA_MAX` with geometric means until
//!    `|KL - epsilon| <= 0.1 epsilon`.

use std::borrow::Cow;

use crate::controller::LinearGaussian;
use crate::error::{shape_error, CoreError, Result};
use crate::kl::{kl_in, KlWorkspace};
use crate::lqr::{KlTerms, OldTerms, Pass};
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

/// What a backward pass at one `eta` gave.
#[derive(Debug, Clone)]
enum Outcome {
    /// `Q_uu` not positive definite (the error, with its step).
    NotPd(CoreError),
    /// Positive definite; the KL of its controller once computed.
    Pd(Option<f64>),
}

/// The eta searches on one model from one old controller: [`EtaSearch::solve`] for any number
/// of KL bounds (the line search asks for several).
///
/// Each search runs the same steps as a search on its own (the PD boundary, then bracketing
/// from `(eta_pd, ETA_MAX)`), and so returns the same solution; what they share is remembered
/// instead of recomputed: the PD boundary, and whether each `eta` already tried gave a PD
/// `Q_uu` and which KL (the bracketing of several bounds starts alike). The backward passes
/// run into two reused sets of arrays (the last success survives a failing pass), and a
/// controller is assembled only for the `eta` returned.
pub struct EtaSearch<'a> {
    model: Cow<'a, LocalModel>,
    prev: &'a LinearGaussian,
    kl_terms: &'a [KlTerms],
    passes: [Pass; 2],
    /// The eta whose pass each slot holds; `latest` is the slot of the last successful pass.
    pass_eta: [Option<f64>; 2],
    latest: usize,
    tried: Vec<(f64, Outcome)>,
    boundary: Option<Result<f64>>,
    kl_workspace: KlWorkspace,
}

impl<'a> EtaSearch<'a> {
    /// The searches on `model` from `prev`, whose terms `kl_terms` ([`KlTerms::of`]) are
    /// computed once by the caller.
    ///
    /// # Errors
    /// `Shape` when `prev` or `kl_terms` do not match the model.
    pub fn new(model: &'a LocalModel, prev: &'a LinearGaussian, kl_terms: &'a [KlTerms]) -> Result<Self> {
        Self::with_model(Cow::Borrowed(model), prev, kl_terms)
    }

    /// [`EtaSearch::new`] on a model of its own.
    ///
    /// # Errors
    /// As [`EtaSearch::new`].
    pub fn owning(model: LocalModel, prev: &'a LinearGaussian, kl_terms: &'a [KlTerms]) -> Result<Self> {
        Self::with_model(Cow::Owned(model), prev, kl_terms)
    }

    fn with_model(model: Cow<'a, LocalModel>, prev: &'a LinearGaussian, kl_terms: &'a [KlTerms]) -> Result<Self> {
        model.check_controller("prev", prev)?;
        let nm = model.state_dim() + model.action_dim();
        let sizes_match =
            kl_terms.len() == model.horizon() && kl_terms.iter().all(|k| k.zz.shape() == (nm, nm) && k.z.len() == nm);
        if !sizes_match {
            return Err(shape_error(
                "kl_terms",
                format!("T = {} steps of (n+m, n+m) = ({nm}, {nm}) and (n+m,)", model.horizon()),
                format!("{} steps of other sizes", kl_terms.len()),
            ));
        }
        let passes = [Pass::for_model(&model), Pass::for_model(&model)];
        let kl_workspace = KlWorkspace::new(&model);
        Ok(Self {
            model,
            prev,
            kl_terms,
            passes,
            pass_eta: [None, None],
            latest: 0,
            tried: Vec::new(),
            boundary: None,
            kl_workspace,
        })
    }

    pub fn model(&self) -> &LocalModel {
        &self.model
    }
    pub fn prev(&self) -> &'a LinearGaussian {
        self.prev
    }
    pub fn kl_terms(&self) -> &'a [KlTerms] {
        self.kl_terms
    }

    fn outcome(&self, eta: f64) -> Option<&Outcome> {
        self.tried.iter().find(|(e, _)| *e == eta).map(|(_, o)| o)
    }

    /// Runs the backward pass at `eta` into the slot that does not hold the last success.
    fn run(&mut self, eta: f64) -> Result<()> {
        let slot = 1 - self.latest;
        self.pass_eta[slot] = None;
        self.passes[slot].run(&self.model, OldTerms::Terms(self.kl_terms), eta)?;
        self.pass_eta[slot] = Some(eta);
        self.latest = slot;
        Ok(())
    }

    /// Whether `Q_uu` is PD at every step for `eta`: `Err` only for errors other than that.
    fn is_pd(&mut self, eta: f64) -> Result<bool> {
        if let Some(outcome) = self.outcome(eta) {
            return Ok(matches!(outcome, Outcome::Pd(_)));
        }
        let outcome = match self.run(eta) {
            Ok(()) => Outcome::Pd(None),
            Err(err @ CoreError::NotPositiveDefinite { .. }) => Outcome::NotPd(err),
            Err(e) => return Err(e),
        };
        let pd = matches!(outcome, Outcome::Pd(_));
        self.tried.push((eta, outcome));
        Ok(pd)
    }

    /// The error of a non-PD `eta` already tried.
    fn failure(&self, eta: f64) -> CoreError {
        match self.outcome(eta) {
            Some(Outcome::NotPd(err)) => err.clone(),
            _ => CoreError::NotPositiveDefinite { step: 0, eta },
        }
    }

    /// The slot holding the pass at `eta`, running it if neither does.
    fn slot_at(&mut self, eta: f64) -> Result<usize> {
        match self.pass_eta.iter().position(|e| *e == Some(eta)) {
            Some(slot) => Ok(slot),
            None => {
                self.run(eta)?;
                Ok(self.latest)
            }
        }
    }

    fn pass_at(&mut self, eta: f64) -> Result<&Pass> {
        let slot = self.slot_at(eta)?;
        Ok(&self.passes[slot])
    }

    /// The KL of the (PD) solution at `eta`.
    fn kl_at(&mut self, eta: f64) -> Result<f64> {
        if let Some(Outcome::Pd(Some(kl))) = self.outcome(eta) {
            return Ok(*kl);
        }
        let slot = self.slot_at(eta)?;
        let kl = kl_in(&mut self.kl_workspace, &self.passes[slot], self.prev, &self.model)?;
        match self.tried.iter_mut().find(|(e, _)| *e == eta) {
            Some((_, outcome)) => *outcome = Outcome::Pd(Some(kl)),
            None => self.tried.push((eta, Outcome::Pd(Some(kl)))),
        }
        Ok(kl)
    }

    fn solution(&mut self, eta: f64, kl: f64) -> Result<Solution> {
        Ok(Solution { controller: self.pass_at(eta)?.controller(), eta, kl })
    }

    /// The smallest `eta` (to 1 %) for which the backward pass succeeds.
    ///
    /// # Errors
    /// `NotPositiveDefinite` when even `ETA_MAX` fails.
    pub fn pd_boundary(&mut self) -> Result<f64> {
        if let Some(found) = &self.boundary {
            return found.clone();
        }
        let found = self.find_boundary();
        self.boundary = Some(found.clone());
        found
    }

    /// Try `ETA_MIN`, grow by 10 until PD, then bisect the boundary in log space to 1 %.
    fn find_boundary(&mut self) -> Result<f64> {
        let mut eta = ETA_MIN;
        let mut last_failure = None;
        loop {
            if self.is_pd(eta)? {
                let Some(mut lo): Option<f64> = last_failure else {
                    return Ok(eta);
                };
                let mut hi = eta;
                while hi / lo >= 1.01 {
                    let mid = (lo * hi).sqrt();
                    if self.is_pd(mid)? {
                        hi = mid;
                    } else {
                        lo = mid;
                    }
                }
                return Ok(hi);
            }
            if eta >= ETA_MAX {
                return Err(self.failure(eta));
            }
            last_failure = Some(eta);
            eta = (eta * 10.0).min(ETA_MAX);
        }
    }

    /// Solves `min E[l] s.t. KL(p_new || p_old) <= epsilon` for the maximum-entropy controller.
    ///
    /// # Errors
    /// As [`solve_eta`].
    pub fn solve(&mut self, epsilon: f64) -> Result<Solution> {
        if !(epsilon.is_finite() && epsilon > 0.0) {
            return Err(crate::error::invalid("epsilon", format!("expected a positive finite number, got {epsilon}")));
        }
        let eta_pd = self.pd_boundary()?;
        let kl = self.kl_at(eta_pd)?;
        if kl <= (1.0 + KL_TOLERANCE) * epsilon {
            return self.solution(eta_pd, kl);
        }
        if !self.is_pd(ETA_MAX)? {
            return Err(self.failure(ETA_MAX));
        }
        let kl_top = self.kl_at(ETA_MAX)?;
        if kl_top > (1.0 + KL_TOLERANCE) * epsilon && kl_top > KL_NOISE {
            return Err(CoreError::EtaSearch {
                message: format!("KL = {kl_top:.3e} > epsilon = {epsilon:.3e} even at eta = {ETA_MAX:.0e}"),
            });
        }
        if kl_top > (1.0 + KL_TOLERANCE) * epsilon {
            return self.solution(ETA_MAX, kl_top);
        }
        let (mut lo, mut hi) = (eta_pd, ETA_MAX);
        let mut feasible = (ETA_MAX, kl_top);
        for _ in 0..MAX_BISECTIONS {
            if hi / lo < 1.0 + 1e-9 {
                break;
            }
            let eta = (lo * hi).sqrt();
            if !self.is_pd(eta)? {
                lo = eta;
                continue;
            }
            let kl = self.kl_at(eta)?;
            if (kl - epsilon).abs() <= KL_TOLERANCE * epsilon {
                return self.solution(eta, kl);
            }
            if kl > epsilon {
                lo = eta;
            } else {
                hi = eta;
                feasible = (eta, kl);
            }
        }
        self.solution(feasible.0, feasible.1)
    }
}

/// The smallest `eta` (to 1 %) for which the backward pass succeeds, with its controller.
///
/// # Errors
/// `NotPositiveDefinite` when even `ETA_MAX` fails.
pub fn pd_boundary(model: &LocalModel, prev: &LinearGaussian) -> Result<(f64, LinearGaussian)> {
    let kl_terms = KlTerms::of(prev);
    let mut search = EtaSearch::new(model, prev, &kl_terms)?;
    let eta = search.pd_boundary()?;
    Ok((eta, search.pass_at(eta)?.controller()))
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

/// [`solve_eta`] with `prev`'s terms computed once by the caller (for several bounds from one
/// old controller and one model, [`EtaSearch`] shares more).
///
/// # Errors
/// As [`solve_eta`]; `Shape` when `prev` or `kl_terms` do not match the model.
pub fn solve_eta_with(
    model: &LocalModel,
    prev: &LinearGaussian,
    kl_terms: &[KlTerms],
    epsilon: f64,
) -> Result<Solution> {
    EtaSearch::new(model, prev, kl_terms)?.solve(epsilon)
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

    #[test]
    fn one_search_for_several_bounds_gives_what_separate_searches_give() {
        let model = kinematic_model(3, 50.0);
        let prev = LinearGaussian::initial(1, 3, &DVector::from_element(3, 0.5), 2.0).unwrap();
        let kl_terms = KlTerms::of(&prev);
        let mut shared = EtaSearch::new(&model, &prev, &kl_terms).unwrap();
        for epsilon in [30.0, 7.5, 1.875, 0.47, 1e6, 30.0] {
            assert_eq!(shared.solve(epsilon).unwrap(), solve_eta(&model, &prev, epsilon).unwrap(), "eps {epsilon}");
        }
        // An indefinite cost: the boundary (and its error) is found once, the same each time.
        let mut indefinite = kinematic_model(1, 0.0);
        indefinite.final_xx = DMatrix::from_element(1, 1, -2.0);
        let prev = LinearGaussian::initial(1, 1, &DVector::zeros(1), 1.0).unwrap();
        let kl_terms = KlTerms::of(&prev);
        let mut shared = EtaSearch::new(&indefinite, &prev, &kl_terms).unwrap();
        for epsilon in [0.1, 10.0] {
            assert_eq!(shared.solve(epsilon), solve_eta(&indefinite, &prev, epsilon));
        }
        assert_eq!(shared.pd_boundary().unwrap(), pd_boundary(&indefinite, &prev).unwrap().0);
    }

    #[test]
    fn mismatched_terms_are_a_shape_error() {
        let model = kinematic_model(2, 1.0);
        let prev = LinearGaussian::initial(1, 2, &DVector::zeros(2), 1.0).unwrap();
        let other = LinearGaussian::initial(2, 2, &DVector::zeros(2), 1.0).unwrap();
        assert!(matches!(EtaSearch::new(&model, &prev, &KlTerms::of(&other)), Err(CoreError::Shape { .. })));
        assert!(matches!(solve_eta_with(&model, &other, &KlTerms::of(&prev), 1.0), Err(CoreError::Shape { .. })));
    }
}
