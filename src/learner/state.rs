//! The learner's saved state: a versioned JSON document of every field (serde), exact when read
//! back, and the checks a document read back passes.

use serde::de::Error as _;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::{reuse, Learner};
use crate::controller::LinearGaussian;
use crate::error::{invalid, shape_error, Result};
use crate::model::LocalModel;
use crate::validate::{check_finite, check_positive};

/// Version of the serialised learner state ([`Learner::to_json`]); bump when its layout
/// changes. Version 2 added the safety envelope; version 1 states (no envelope) are still read.
pub const STATE_VERSION: u32 = 2;

/// The state as JSON.
impl Learner {
    /// The whole state as a JSON document (`{"version": 2, "config": ..., ...}`), exact: read
    /// back by [`Learner::from_json`] it continues bit for bit.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a learner's state is plain numbers and strings")
    }

    /// A learner from [`Learner::to_json`]'s document.
    ///
    /// # Errors
    /// `Invalid` (argument `state`) for a document that is not a learner state of this
    /// version, or whose fields are out of range or disagree with each other.
    pub fn from_json(json: &str) -> Result<Self> {
        serde_json::from_str(json).map_err(|e| invalid("state", e.to_string()))
    }

    /// The checks of a state read back: the configuration, the controllers' sizes, and every
    /// number in its range.
    fn validate_state(&self) -> Result<()> {
        self.config.validate()?;
        let config = &self.config;
        let shape = (config.horizon, config.u0.len(), config.x0.len());
        let check_shape = |name: &str, got: (usize, usize, usize)| {
            if got != shape {
                return Err(shape_error(
                    name,
                    format!("(T, m, n) = {shape:?} like the configuration"),
                    format!("{got:?}"),
                ));
            }
            Ok(())
        };
        let check_controller =
            |name: &str, c: &LinearGaussian| check_shape(name, (c.horizon(), c.action_dim(), c.state_dim()));
        let check_model = |name: &str, m: &LocalModel| check_shape(name, (m.horizon(), m.action_dim(), m.state_dim()));
        check_controller("controller", &self.controller)?;
        if !reuse::fits(&self.past, self.memory_capacity()) {
            let capacity = self.memory_capacity();
            return Err(invalid("past", format!("expected at most {capacity} past samples (or a single batch)")));
        }
        let point_width = config.task_model().map_or(0, |t| t.targets.len());
        for batch in &self.past {
            batch.check(config.horizon, config.x0.len(), config.u0.len(), point_width)?;
        }
        if self.controller.envelope.is_some() {
            return Err(invalid("controller", "the stored controller carries no envelope (the configuration does)"));
        }
        check_positive("epsilon", self.epsilon)?;
        if let Some(eta) = self.eta {
            check_positive("eta", eta)?;
        }
        if let Some(cost) = self.baseline_cost {
            check_finite("baseline_cost", &[cost])?;
        }
        if let Some(a) = &self.accepted {
            check_model("accepted.model", &a.model)?;
            check_controller("accepted.sampler", &a.sampler)?;
            check_finite("accepted", &[a.batch_cost, a.step_kl])?;
        }
        if let Some(g) = &self.gps {
            check_model("gps.model", &g.model)?;
            check_controller("gps.sampler", &g.sampler)?;
            check_controller("gps.proposed", &g.proposed)?;
            check_finite("gps.batch_cost", &[g.batch_cost])?;
        }
        if let Some(p) = &self.pending {
            if p.candidates.is_empty() {
                return Err(invalid("pending", "expected at least one candidate"));
            }
            for c in &p.candidates {
                check_controller("pending.candidates", &c.controller)?;
                check_positive("pending.candidates.epsilon", c.epsilon)?;
                check_positive("pending.candidates.eta", c.eta)?;
                check_finite("pending.candidates.kl", &[c.kl])?;
            }
            check_finite("pending.batch_cost", &[p.batch_cost])?;
            check_finite("pending.cost_r2", &p.cost_r2)?;
            match (&p.secant_model, config.task_model()) {
                (Some(secant), Some(task)) => {
                    check_model("pending.secant_model.model", &secant.model)?;
                    let (rows, cols) = (task.targets.len(), self.state_dim());
                    if secant.jacobians.len() != config.horizon
                        || secant
                            .jacobians
                            .iter()
                            .any(|j| j.shape() != (rows, cols) || j.iter().any(|v| !v.is_finite()))
                    {
                        return Err(invalid(
                            "pending.secant_model.jacobians",
                            format!("expected {} finite ({rows}, {cols}) matrices", config.horizon),
                        ));
                    }
                }
                (Some(_), None) => {
                    return Err(invalid("pending.secant_model", "only the 'task' cost model takes secant steps"));
                }
                (None, _) if p.is_secant_step() => {
                    return Err(invalid("pending", "a secant step (batch_size 0) needs its model"));
                }
                (None, _) => {}
            }
            if !p.with_baseline && self.baseline_cost.is_none() {
                return Err(invalid("pending", "candidates without a baseline need a known baseline_cost"));
            }
        }
        match (&self.reference, config.task_model()) {
            (Some(r), Some(task)) => r.validate(config, task),
            (Some(_), None) => Err(invalid("reference", "only the 'task' cost model keeps a reference rollout")),
            (None, _) => Ok(()),
        }
    }
}

/// The serialised form: the version, then the fields.
#[derive(Serialize)]
struct Versioned<'a> {
    version: u32,
    #[serde(flatten)]
    learner: Fields<'a>,
}

/// The derived (remote) serialisation of the fields, as a `Serialize` value for `flatten`.
struct Fields<'a>(&'a Learner);

impl Serialize for Fields<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        Learner::serialize(self.0, s)
    }
}

impl Serialize for Learner {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        Versioned { version: STATE_VERSION, learner: Fields(self) }.serialize(s)
    }
}

impl<'de> Deserialize<'de> for Learner {
    /// Reads a state of version [`STATE_VERSION`] and checks it.
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let mut document = serde_json::Map::deserialize(d)?;
        let version = document.remove("version").and_then(|v| v.as_u64());
        if !version.is_some_and(|v| (1..=u64::from(STATE_VERSION)).contains(&v)) {
            let found = version.map_or("none".to_string(), |v| v.to_string());
            return Err(D::Error::custom(format!(
                "version {found} is not supported (this ilqg_rs reads versions 1 to {STATE_VERSION})"
            )));
        }
        let learner = Learner::deserialize(serde_json::Value::Object(document)).map_err(D::Error::custom)?;
        learner.validate_state().map_err(D::Error::custom)?;
        Ok(learner)
    }
}
