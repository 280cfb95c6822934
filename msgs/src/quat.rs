//! The one conversion between the `[x, y, z, w]` quaternions every message here stores (ROS's
//! order) and nalgebra's (w first inside).

use nalgebra::{Quaternion, UnitQuaternion};

/// `[x, y, z, w]` → a unit quaternion (normalised: a slightly off message still rotates).
pub fn from_xyzw(q: [f64; 4]) -> UnitQuaternion<f64> {
    let [x, y, z, w] = q;
    UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
}

/// `[x, y, z, w]` as stored, not renormalised (lockstep replay re-runs on a message's exact
/// bits).
pub fn from_xyzw_unchecked(q: [f64; 4]) -> UnitQuaternion<f64> {
    let [x, y, z, w] = q;
    UnitQuaternion::new_unchecked(Quaternion::new(w, x, y, z))
}

/// A unit quaternion → `[x, y, z, w]`.
pub fn to_xyzw(q: &UnitQuaternion<f64>) -> [f64; 4] {
    [q.i, q.j, q.k, q.w]
}

#[cfg(test)]
mod tests {
    #[test]
    fn round_trip_keeps_the_order() {
        let q = super::from_xyzw([0.0, 0.0, 1.0, 0.0]); // half a turn about z
        assert!((q.angle() - std::f64::consts::PI).abs() < 1e-12);
        assert_eq!(super::to_xyzw(&q), [0.0, 0.0, 1.0, 0.0]);
    }
}
