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
