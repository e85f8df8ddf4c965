//! The safety envelope: every command that leaves the library for an arm is checked here.
//!
//! Notation: `u` the commanded joint target `(m,)`, `x` the current joints `(m,)`, in the
//! task's units (degrees for the iiwa). The allowed box of joint `i` is
//!
//! ```text
//! [low_i, high_i] ∩ [x_i - max_step_i, x_i + max_step_i] ∩ [center_i - max_distance_i, center_i + max_distance_i]
//! ```
//!
//! (joint limits with their margin already applied by the caller, the maximum change per
//! step, the maximum distance from the start pose `center`). A command outside its box is
//! clamped into it ([`EnvelopeMode::Clip`]) or refused ([`EnvelopeMode::Refuse`]); an empty
//! box (the arm is already farther than `max_step` from the allowed range) and NaN/Inf are
//! always errors, never passed through.

use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{invalid, shape_error, CoreError, Result};
use crate::validate::check_finite;

/// What [`SafetyEnvelope::apply`] does with a command outside the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EnvelopeMode {
    /// Clamp each joint into its allowed box.
    Clip,
    /// Return [`CoreError::Envelope`] and leave the command unchanged.
    Refuse,
}

impl EnvelopeMode {
    /// # Errors
    /// `Invalid` for a name other than `"clip"` or `"refuse"`.
    pub fn parse(name: &str) -> Result<Self> {
        match name {
            "clip" => Ok(EnvelopeMode::Clip),
            "refuse" => Ok(EnvelopeMode::Refuse),
            other => Err(invalid("mode", format!("expected 'clip' or 'refuse', got '{other}'"))),
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            EnvelopeMode::Clip => "clip",
            EnvelopeMode::Refuse => "refuse",
        }
    }
}

/// Joint limits, maximum step and maximum distance from a center, each `(m,)`.
///
/// Fields are private so that every envelope is a validated one; read them with the getters.
/// A deserialised envelope passes [`SafetyEnvelope::new`]'s checks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
// remote = "Self": the derives become inherent functions; the trait impls below add the checks.
#[serde(remote = "Self", deny_unknown_fields)]
pub struct SafetyEnvelope {
    low: Vec<f64>,
    high: Vec<f64>,
    max_step: Option<Vec<f64>>,
    center: Option<Vec<f64>>,
    max_distance: Option<Vec<f64>>,
    mode: EnvelopeMode,
}

impl Serialize for SafetyEnvelope {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        SafetyEnvelope::serialize(self, s)
    }
}

impl<'de> Deserialize<'de> for SafetyEnvelope {
    /// Reads an envelope and checks it as [`SafetyEnvelope::new`] does.
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let e = SafetyEnvelope::deserialize(d)?;
        Self::new(e.low, e.high, e.max_step, e.center, e.max_distance, e.mode).map_err(D::Error::custom)
    }
}

impl SafetyEnvelope {
    /// Builds an envelope from `low`, `high` `(m,)` (`low_i < high_i`), optional `max_step`
    /// `(m,)` (>= 0, bounds `|u - x|`), optional `max_distance` `(m,)` (>= 0, bounds
    /// `|u - center|`) with its `center` `(m,)`, which is required exactly when
    /// `max_distance` is given (for the learner: its start state `x0`).
    ///
    /// # Errors
    /// `Shape` for `m = 0` or sizes that differ from `low`'s, `NonFinite`, `Invalid` for
    /// `low_i >= high_i`, a negative `max_step`/`max_distance`, or `center` without
    /// `max_distance` (or the reverse).
    pub fn new(
        low: Vec<f64>,
        high: Vec<f64>,
        max_step: Option<Vec<f64>>,
        center: Option<Vec<f64>>,
        max_distance: Option<Vec<f64>>,
        mode: EnvelopeMode,
    ) -> Result<Self> {
        let m = low.len();
        if m == 0 {
            return Err(shape_error("low", "(m,) with m >= 1".into(), "(0,)".into()));
        }
        let optional = [("max_step", &max_step), ("center", &center), ("max_distance", &max_distance)];
        let given = optional.iter().filter_map(|(name, v)| v.as_ref().map(|v| (*name, v)));
        for (name, values) in std::iter::once(("low", &low)).chain(std::iter::once(("high", &high))).chain(given) {
            if values.len() != m {
                return Err(shape_error(name, format!("(m,) = ({m},) like low"), format!("({},)", values.len())));
            }
            check_finite(name, values)?;
        }
        if let Some(i) = (0..m).find(|&i| low[i] >= high[i]) {
            return Err(invalid(
                "low",
                format!("expected low < high, got low[{i}] = {} >= high[{i}] = {}", low[i], high[i]),
            ));
        }
        for (name, values) in [("max_step", &max_step), ("max_distance", &max_distance)] {
            if let Some(i) = values.as_ref().and_then(|v| v.iter().position(|&d| d < 0.0)) {
                return Err(invalid(
                    name,
                    format!("expected values >= 0, got {name}[{i}] = {}", values.as_ref().unwrap()[i]),
                ));
            }
        }
        if center.is_some() != max_distance.is_some() {
            return Err(invalid("center", "center and max_distance go together: give both or neither"));
        }
        Ok(Self { low, high, max_step, center, max_distance, mode })
    }

    /// m, the number of joints.
    pub fn dim(&self) -> usize {
        self.low.len()
    }
    pub fn low(&self) -> &[f64] {
        &self.low
    }
    pub fn high(&self) -> &[f64] {
        &self.high
    }
    pub fn max_step(&self) -> Option<&[f64]> {
        self.max_step.as_deref()
    }
    pub fn center(&self) -> Option<&[f64]> {
        self.center.as_deref()
    }
    pub fn max_distance(&self) -> Option<&[f64]> {
        self.max_distance.as_deref()
    }
    pub fn mode(&self) -> EnvelopeMode {
        self.mode
    }

    /// Whether the envelope bounds a command relative to the current joints (`max_step`), so
    /// that the state it is given must be the joints `(m,)`; otherwise any state will do (a
    /// box, and a distance from a fixed centre, bound torques as well as joint targets).
    pub fn needs_joints(&self) -> bool {
        self.max_step.is_some()
    }

    /// The allowed box `(lo, hi)` of each joint for the current joints `x` (`(m,)` with a
    /// `max_step`; any state without one, unused); `lo > hi` when it is empty.
    ///
    /// # Errors
    /// `Shape` for a wrong length, `NonFinite` for NaN/Inf in `x`.
    pub fn allowed(&self, x: &[f64]) -> Result<Vec<(f64, f64)>> {
        let m = self.dim();
        if self.needs_joints() && x.len() != m {
            return Err(shape_error("x", format!("(m,) = ({m},)"), format!("({},)", x.len())));
        }
        check_finite("x", x)?;
        Ok((0..m)
            .map(|i| {
                let (mut lo, mut hi) = (self.low[i], self.high[i]);
                if let Some(step) = &self.max_step {
                    lo = lo.max(x[i] - step[i]);
                    hi = hi.min(x[i] + step[i]);
                }
                if let (Some(center), Some(distance)) = (&self.center, &self.max_distance) {
                    lo = lo.max(center[i] - distance[i]);
                    hi = hi.min(center[i] + distance[i]);
                }
                (lo, hi)
            })
            .collect())
    }

    /// Whether the command `u` `(m,)` lies in the envelope at the current joints `x` `(m,)`
    /// (false when a joint's box is empty).
    ///
    /// # Errors
    /// `Shape`, `NonFinite` for NaN/Inf in `u` or `x`.
    pub fn contains(&self, u: &[f64], x: &[f64]) -> Result<bool> {
        let boxes = self.checked_boxes(u, x)?;
        Ok(u.iter().zip(&boxes).all(|(&ui, &(lo, hi))| lo <= ui && ui <= hi))
    }

    /// Brings the command `u` `(m,)` into the envelope at the current joints `x` `(m,)`:
    /// `Clip` clamps each joint into its box and returns whether anything changed; `Refuse`
    /// returns `Ok(false)` for a command inside and an error otherwise. On error `u` is
    /// unchanged.
    ///
    /// # Errors
    /// `Envelope` for an empty box (any mode) or a command outside (`Refuse`); `Shape`,
    /// `NonFinite` for NaN/Inf in `u` or `x`.
    pub fn apply(&self, u: &mut [f64], x: &[f64]) -> Result<bool> {
        let boxes = self.checked_boxes(u, x)?;
        let violation = |refuse_outside: bool| {
            boxes.iter().enumerate().find(|&(i, &(lo, hi))| lo > hi || (refuse_outside && !(lo <= u[i] && u[i] <= hi)))
        };
        // First empty boxes (an error in any mode), then, when refusing, commands outside.
        for refuse_outside in [false, self.mode == EnvelopeMode::Refuse] {
            if let Some((joint, &allowed)) = violation(refuse_outside) {
                return Err(CoreError::Envelope { joint, value: u[joint], allowed });
            }
        }
        if self.mode == EnvelopeMode::Refuse {
            return Ok(false);
        }
        let mut changed = false;
        for (ui, (lo, hi)) in u.iter_mut().zip(boxes) {
            let clamped = ui.clamp(lo, hi);
            changed |= clamped != *ui;
            *ui = clamped;
        }
        Ok(changed)
    }

    fn checked_boxes(&self, u: &[f64], x: &[f64]) -> Result<Vec<(f64, f64)>> {
        let m = self.dim();
        if u.len() != m {
            return Err(shape_error("u", format!("(m,) = ({m},)"), format!("({},)", u.len())));
        }
        check_finite("u", u)?;
        self.allowed(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn envelope(mode: EnvelopeMode) -> SafetyEnvelope {
        SafetyEnvelope::new(
            vec![-10.0, -10.0],
            vec![10.0, 10.0],
            Some(vec![2.0, 2.0]),
            Some(vec![1.0, -6.0]),
            Some(vec![5.0, 5.0]),
            mode,
        )
        .unwrap()
    }

    #[test]
    fn a_box_takes_any_state_and_a_max_step_only_the_joints() {
        let boxed =
            SafetyEnvelope::new(vec![-1.0, -1.0], vec![1.0, 1.0], None, None, None, EnvelopeMode::Clip).unwrap();
        let mut u = [3.0, -0.5];
        assert!(boxed.apply(&mut u, &[0.0; 14]).unwrap());
        assert_eq!(u, [1.0, -0.5]);
        assert!(!boxed.needs_joints() && envelope(EnvelopeMode::Clip).needs_joints());
        assert!(envelope(EnvelopeMode::Clip).allowed(&[0.0; 3]).is_err());
    }

    #[test]
    fn clip_clamps_into_the_intersection() {
        let e = envelope(EnvelopeMode::Clip);
        // Joint 0: [-10, 10] ∩ [4, 8] (step around x = 6) ∩ [-4, 6] = [4, 6].
        // Joint 1: [-10, 10] ∩ [-11, -7] ∩ [-11, -1] = [-10, -7].
        let x = [6.0, -9.0];
        assert_eq!(e.allowed(&x).unwrap(), vec![(4.0, 6.0), (-10.0, -7.0)]);
        let mut u = [9.0, -20.0];
        assert!(e.apply(&mut u, &x).unwrap());
        assert_eq!(u, [6.0, -10.0]);
        let mut inside = [5.0, -8.0];
        assert!(!e.apply(&mut inside, &x).unwrap());
        assert_eq!(inside, [5.0, -8.0]);
    }

    #[test]
    fn each_constraint_alone() {
        let limits = SafetyEnvelope::new(vec![0.0], vec![1.0], None, None, None, EnvelopeMode::Clip).unwrap();
        let mut u = [3.0];
        limits.apply(&mut u, &[100.0]).unwrap();
        assert_eq!(u, [1.0]);
        let step = SafetyEnvelope::new(vec![-1e3], vec![1e3], Some(vec![0.5]), None, None, EnvelopeMode::Clip).unwrap();
        let mut u = [3.0];
        step.apply(&mut u, &[2.0]).unwrap();
        assert_eq!(u, [2.5]);
        let distance =
            SafetyEnvelope::new(vec![-1e3], vec![1e3], None, Some(vec![1.0]), Some(vec![0.25]), EnvelopeMode::Clip)
                .unwrap();
        let mut u = [0.0];
        distance.apply(&mut u, &[0.0]).unwrap();
        assert_eq!(u, [0.75]);
    }

    #[test]
    fn refuse_leaves_the_command_and_names_the_joint() {
        let e = envelope(EnvelopeMode::Refuse);
        let mut u = [5.0, -20.0];
        let err = e.apply(&mut u, &[6.0, -9.0]).unwrap_err();
        assert_eq!(err, CoreError::Envelope { joint: 1, value: -20.0, allowed: (-10.0, -7.0) });
        assert_eq!(u, [5.0, -20.0]);
        let mut ok = [5.0, -8.0];
        assert!(!e.apply(&mut ok, &[6.0, -9.0]).unwrap());
    }

    #[test]
    fn empty_box_and_non_finite_are_errors_in_both_modes() {
        for mode in [EnvelopeMode::Clip, EnvelopeMode::Refuse] {
            let e = envelope(mode);
            // x far above the limits: [.., 10] ∩ [48, 52] is empty.
            let mut u = [0.0, 0.0];
            assert!(matches!(e.apply(&mut u, &[50.0, 0.0]), Err(CoreError::Envelope { joint: 0, .. })));
            assert_eq!(u, [0.0, 0.0]);
            assert!(!e.contains(&u, &[50.0, 0.0]).unwrap());
            assert!(matches!(e.apply(&mut [f64::NAN, 0.0], &[0.0, 0.0]), Err(CoreError::NonFinite { .. })));
            assert!(matches!(e.apply(&mut [0.0, 0.0], &[0.0, f64::INFINITY]), Err(CoreError::NonFinite { .. })));
            assert!(matches!(e.apply(&mut [0.0], &[0.0, 0.0]), Err(CoreError::Shape { .. })));
        }
    }

    #[test]
    fn construction_is_validated() {
        let clip = EnvelopeMode::Clip;
        assert!(SafetyEnvelope::new(vec![], vec![], None, None, None, clip).is_err());
        assert!(SafetyEnvelope::new(vec![1.0], vec![1.0], None, None, None, clip).is_err());
        assert!(SafetyEnvelope::new(vec![0.0], vec![1.0, 2.0], None, None, None, clip).is_err());
        assert!(SafetyEnvelope::new(vec![f64::NAN], vec![1.0], None, None, None, clip).is_err());
        assert!(SafetyEnvelope::new(vec![0.0], vec![1.0], Some(vec![-1.0]), None, None, clip).is_err());
        assert!(SafetyEnvelope::new(vec![0.0], vec![1.0], None, None, Some(vec![1.0]), clip).is_err());
        assert!(SafetyEnvelope::new(vec![0.0], vec![1.0], None, Some(vec![0.5]), None, clip).is_err());
        assert!(
            SafetyEnvelope::new(vec![0.0], vec![1.0], Some(vec![0.0]), Some(vec![0.5]), Some(vec![0.0]), clip).is_ok()
        );
        assert!(EnvelopeMode::parse("warn").is_err());
    }

    #[test]
    fn an_enveloped_controller_acts_inside() {
        use nalgebra::{DMatrix, DVector};
        let plain = crate::LinearGaussian::initial(1, 2, &DVector::from_vec(vec![30.0, -30.0]), 1.0).unwrap();
        let mut u = [0.0; 2];
        assert!(!plain.act(0, &[0.0, 0.0], None, &mut u).unwrap());
        assert_eq!(u, [30.0, -30.0]);
        let e = envelope(EnvelopeMode::Clip);
        let enveloped = plain.with_envelope(Some(e.clone())).unwrap();
        assert!(enveloped.act(0, &[0.0, 0.0], Some(&[0.5, 0.5]), &mut u).unwrap());
        assert_eq!(u, [2.0, -2.0]);
        let wide = crate::LinearGaussian::new(
            vec![DMatrix::zeros(2, 3)],
            vec![DVector::zeros(2)],
            vec![DMatrix::identity(2, 2)],
        )
        .unwrap();
        assert!(matches!(wide.with_envelope(Some(e)), Err(CoreError::Shape { .. })));
    }
}
