//! The hand on the handle: a mass pulled towards where the hand wants to be by a grip spring and
//! damper, pushed by the device's force. m ẍ = k (x_hand − x) − b ẋ + F.

use nalgebra::Vector3;

#[derive(Clone, Copy, Debug)]
pub struct HandModel {
    /// Handle plus fingers, kg.
    pub mass: f64,
    /// Grip stiffness, N/m.
    pub stiffness: f64,
    /// Grip damping, N·s/m.
    pub damping: f64,
    pub x: Vector3<f64>,
    pub v: Vector3<f64>,
}

impl HandModel {
    /// Typical values for a pen-held stylus: 0.1 kg, 300 N/m, 6 N·s/m (about critically damped).
    pub fn new(at: Vector3<f64>) -> Self {
        Self {
            mass: 0.1,
            stiffness: 300.0,
            damping: 6.0,
            x: at,
            v: Vector3::zeros(),
        }
    }

    /// Advance by dt (semi-implicit Euler: stable for dt below 2/√(k/m), ~36 ms here).
    pub fn step(&mut self, hand: &Vector3<f64>, force: &Vector3<f64>, dt: f64) {
        let f = (hand - self.x) * self.stiffness - self.v * self.damping + force;
        self.v += f / self.mass * dt;
        self.x += self.v * dt;
    }

    pub fn energy(&self, hand: &Vector3<f64>) -> f64 {
        0.5 * self.mass * self.v.norm_squared()
            + 0.5 * self.stiffness * (hand - self.x).norm_squared()
    }
}

/// A hand on the handle that follows a script (where the hand aims) while the rendered force
/// pushes back, and what it felt over its last half second: what both devsims (shared memory
/// and ROS 2) close the loop through.
#[derive(Clone, Debug)]
pub struct HeldHandle {
    pub hand: HandModel,
    /// The last 0.5 s at 1 kHz: (aim z, handle z, force z).
    recent: std::collections::VecDeque<(f64, f64, f64)>,
}

impl HeldHandle {
    pub fn new(at: Vector3<f64>) -> Self {
        Self {
            hand: HandModel::new(at),
            recent: std::collections::VecDeque::with_capacity(600),
        }
    }

    /// One period of `dt` s: the hand aims at `aim`, the device pushes with `force`; the
    /// handle's new position.
    pub fn step(&mut self, aim: &Vector3<f64>, force: &Vector3<f64>, dt: f64) -> Vector3<f64> {
        self.hand.step(aim, force, dt);
        if self.recent.len() == 500 {
            self.recent.pop_front();
        }
        self.recent.push_back((aim.z, self.hand.x.z, force.z));
        self.hand.x
    }

    /// What the device felt: the forces it received and the means of its last 0.5 s.
    pub fn summary(&self, forces_received: u64) -> HandSummary {
        let n = self.recent.len().max(1) as f64;
        let mean = |f: fn(&(f64, f64, f64)) -> f64| self.recent.iter().map(f).sum::<f64>() / n;
        HandSummary {
            forces_received,
            hand_stiffness: self.hand.stiffness,
            last_0_5_s: LastHalfSecond {
                aim_z: mean(|r| r.0),
                handle_z: mean(|r| r.1),
                force_z: mean(|r| r.2),
            },
        }
    }
}

/// What a held device felt: the forces it received and, over its last 0.5 s, where the hand
/// aimed, where the handle was and the force on it (means, z). At rest the handle sits at
/// aim + F / k_grip.
#[derive(Clone, Debug, serde::Serialize)]
pub struct HandSummary {
    pub forces_received: u64,
    pub hand_stiffness: f64,
    pub last_0_5_s: LastHalfSecond,
}

#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct LastHalfSecond {
    pub aim_z: f64,
    pub handle_z: f64,
    pub force_z: f64,
}
