//! The safety chain: device limits and the time-domain passivity controller.

use nalgebra::Vector3;

/// What a device can take (ROS device profiles in issue 04 fill these from config).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceProfile {
    /// Largest force magnitude, N (Geomagic Touch: 3.3 N peak).
    pub max_force: f64,
    /// Largest change of force per second, N/s.
    pub max_force_rate: f64,
    /// Largest torque magnitude, N·m (0 = the device renders no torque).
    pub max_torque: f64,
    /// Poses outside ±workspace m on any axis are rejected.
    pub workspace: f64,
}

impl Default for DeviceProfile {
    fn default() -> Self {
        Self {
            max_force: 3.3,
            max_force_rate: 500.0,
            max_torque: 0.0,
            workspace: 2.0,
        }
    }
}

impl DeviceProfile {
    /// Clamp the change from `last` to `rate·dt`, then the magnitude to `max_force`.
    pub fn limit_force(
        &self,
        f: &Vector3<f64>,
        last: &Vector3<f64>,
        dt: f64,
    ) -> (Vector3<f64>, bool) {
        let mut out = *f;
        let mut limited = false;
        let step = self.max_force_rate * dt;
        let d = out - last;
        if d.norm() > step {
            out = last + d * (step / d.norm());
            limited = true;
        }
        if out.norm() > self.max_force {
            out *= self.max_force / out.norm();
            limited = true;
        }
        (out, limited)
    }

    pub fn limit_torque(&self, t: &Vector3<f64>) -> (Vector3<f64>, bool) {
        if t.norm() > self.max_torque {
            if self.max_torque <= 0.0 {
                // a device without torque output: nothing to limit, torque is simply not rendered
                return (Vector3::zeros(), false);
            }
            return (t * (self.max_torque / t.norm()), true);
        }
        (*t, false)
    }
}

/// Time-domain passivity observer/controller (Hannaford & Ryu 2002) on the translational port:
/// the observer integrates the energy the user has put into the virtual environment; if it goes
/// negative the environment has produced energy, and a variable damper removes it in the same tick.
#[derive(Clone, Copy, Debug, Default)]
pub struct Passivity {
    /// Energy absorbed by the environment so far, J (≥ 0 when passive).
    pub energy: f64,
}

impl Passivity {
    /// `f`: force on the hand, `v`: tool velocity. Returns the damping force to add.
    pub fn control(
        &mut self,
        f: &Vector3<f64>,
        v: &Vector3<f64>,
        dt: f64,
        max_damping: f64,
    ) -> Vector3<f64> {
        if !(dt > 0.0) || !v.iter().all(|c| c.is_finite()) || !f.iter().all(|c| c.is_finite()) {
            return Vector3::zeros();
        }
        // work done by the user on the environment this tick: the hand pushes against f
        self.energy += -f.dot(v) * dt;
        let v2 = v.norm_squared();
        if self.energy >= 0.0 || v2 < 1e-12 {
            return Vector3::zeros();
        }
        let alpha = (-self.energy / (v2 * dt)).min(max_damping);
        // the damper dissipates α|v|²·dt this tick
        self.energy += alpha * v2 * dt;
        -v * alpha
    }
}
