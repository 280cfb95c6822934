//! Evaluating a contact model away from the pose it was computed at.

use incise_msgs::shm::{ContactModel, ContactPoint, MAX_CONTACTS};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// How the 1 kHz loop uses a model between updates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Extrapolation {
    /// Evaluate the contacts at the current pose (unilateral), with the model's stiffness.
    Model,
    /// Zero-order hold: the model's wrench as it was (the baseline extrapolation beats).
    Hold,
}

/// A model ready for evaluation (precomputed once when it arrives; no allocation).
#[derive(Clone, Copy, Debug)]
pub struct Prepared {
    pub seq: u64,
    pub stamp_ns: u64,
    position: Vector3<f64>,
    orientation: UnitQuaternion<f64>,
    force: Vector3<f64>,
    torque: Vector3<f64>,
    /// Share of a tool displacement that becomes penetration: the compliant stiffness over the
    /// penalty stiffness along the model's force direction (1 = rigid tissue).
    compliance: f64,
    n: usize,
    contacts: [ContactPoint; MAX_CONTACTS],
}

impl Prepared {
    pub fn new(m: &ContactModel) -> Self {
        let block = |k: &[f64; 36]| Matrix3::from_fn(|r, c| k[r * 6 + c]);
        let (kc, kp) = (block(&m.stiffness), block(&m.penalty_stiffness));
        let force = Vector3::new(m.wrench[0], m.wrench[1], m.wrench[2]);
        let mut u = -force;
        if u.norm() == 0.0 {
            u = m.contacts().iter().map(|c| Vector3::from(c.normal)).sum();
        }
        let compliance = if u.norm() > 0.0 {
            let u = u.normalize();
            let (a, b) = ((u.transpose() * kc * u)[0], (u.transpose() * kp * u)[0]);
            if b > 0.0 && a.is_finite() {
                (a / b).clamp(0.0, 1.0)
            } else {
                1.0
            }
        } else {
            1.0
        };
        Self {
            seq: m.seq,
            stamp_ns: m.stamp_ns,
            position: Vector3::from(m.position),
            orientation: incise_msgs::quat::from_xyzw(m.orientation),
            force,
            torque: Vector3::new(m.wrench[3], m.wrench[4], m.wrench[5]),
            compliance,
            n: m.n_contacts as usize,
            contacts: m.contacts,
        }
    }

    /// Force and torque on the tool at pose (x, q): each contact's penetration moves with the tool
    /// (scaled by the tissue's compliance) and is clamped at zero, so moving away releases it.
    pub fn evaluate(
        &self,
        x: &Vector3<f64>,
        q: &UnitQuaternion<f64>,
        mode: Extrapolation,
    ) -> (Vector3<f64>, Vector3<f64>) {
        if mode == Extrapolation::Hold {
            return (self.force, self.torque);
        }
        let v = x - self.position;
        let w = (q * self.orientation.inverse()).scaled_axis();
        let mut f = Vector3::zeros();
        let mut tau = Vector3::zeros();
        for c in &self.contacts[..self.n] {
            let n = Vector3::from(c.normal);
            let r = Vector3::from(c.point) - self.position;
            // the tool point at r moves by v + ω × r; along n that deepens the contact
            let d = c.depth + self.compliance * n.dot(&(v + w.cross(&r)));
            if d > 0.0 {
                let fc = -n * (c.stiffness * d);
                f += fc;
                tau += (r + v).cross(&fc);
            }
        }
        (f, tau)
    }
}
