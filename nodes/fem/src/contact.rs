//! The contact model the fem hands the haptic loop (paper §3.4, DESIGN.md "Haptic coupling"):
//! the tool's wrench at a pose, its stiffness (the penalty springs in series with the tissue's
//! compliance) and the contacts, to be extrapolated at 1 kHz between fem steps.

use crate::tool::Pose;
use nalgebra::{SMatrix, Vector3, Vector6};

/// One contact between the repulsion shape and a surface vertex (world frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Contact {
    /// The deformed surface point, m.
    pub point: Vector3<f64>,
    /// Unit normal out of the tool: the direction the tissue is pushed.
    pub normal: Vector3<f64>,
    /// Penetration depth, m (> 0).
    pub depth: f64,
    /// Penalty stiffness of this contact, N/m.
    pub stiffness: f64,
}

/// What the haptic loop needs to extrapolate the force near `pose` (DESIGN.md "Haptic coupling").
#[derive(Clone, Debug, PartialEq)]
pub struct ContactModel {
    pub pose: Pose,
    /// Force (N) and torque about the tool origin (N·m) on the tool, world frame.
    pub wrench: Vector6<f64>,
    /// −∂wrench/∂(tool twist) at `pose`, [v; ω] ordering, world frame: the penalty springs in
    /// series with the tissue's static compliance. Symmetric positive semi-definite.
    pub stiffness: SMatrix<f64, 6, 6>,
    /// Stiffness of the penalty springs alone (rigid tissue), for comparison.
    pub penalty_stiffness: SMatrix<f64, 6, 6>,
    pub contacts: Vec<Contact>,
}

impl ContactModel {
    /// The fixed-size shared-memory form the haptic loop reads (`incise/sim/contact`).
    pub fn to_msg(
        &self,
        seq: u64,
        stamp_ns: u64,
        tool_id: u32,
        sim_step: u64,
    ) -> incise_msgs::shm::ContactModel {
        use incise_msgs::shm::ContactPoint;
        let mut m = incise_msgs::shm::ContactModel {
            seq,
            stamp_ns,
            tool_id,
            sim_step,
            ..Default::default()
        };
        m.position = [
            self.pose.position.x,
            self.pose.position.y,
            self.pose.position.z,
        ];
        m.orientation = incise_msgs::quat::to_xyzw(&self.pose.rotation);
        m.wrench.copy_from_slice(self.wrench.as_slice());
        for r in 0..6 {
            for c in 0..6 {
                m.stiffness[r * 6 + c] = self.stiffness[(r, c)];
                m.penalty_stiffness[r * 6 + c] = self.penalty_stiffness[(r, c)];
            }
        }
        let points: Vec<ContactPoint> = self
            .contacts
            .iter()
            .map(|c| ContactPoint {
                point: c.point.into(),
                normal: c.normal.into(),
                depth: c.depth,
                stiffness: c.stiffness,
            })
            .collect();
        m.set_contacts(&points);
        m
    }

    pub(crate) fn empty(pose: Pose) -> Self {
        Self {
            pose,
            wrench: Vector6::zeros(),
            stiffness: SMatrix::zeros(),
            penalty_stiffness: SMatrix::zeros(),
            contacts: Vec::new(),
        }
    }
}

impl ContactModel {
    /// One contact at world point `p` (normal `n` out of the tool, `depth`, stiffness `k`) of a
    /// tool at `origin`: its force, torque and penalty stiffness join the model's.
    pub(crate) fn add(
        &mut self,
        origin: Vector3<f64>,
        p: Vector3<f64>,
        n: Vector3<f64>,
        depth: f64,
        k: f64,
    ) {
        let f = n * (k * depth); // on the tissue
        let r = p - origin;
        let mut w = Vector6::zeros();
        w.fixed_rows_mut::<3>(0).copy_from(&(-f));
        w.fixed_rows_mut::<3>(3).copy_from(&r.cross(&(-f)));
        self.wrench += w;
        let a6 = contact_row(&r, &n);
        self.penalty_stiffness += a6 * a6.transpose() * k;
        self.contacts.push(Contact {
            point: p,
            normal: n,
            depth,
            stiffness: k,
        });
    }
}

/// Two unit vectors across `n` (with `n`, an orthonormal basis).
pub(crate) fn perpendiculars(n: &Vector3<f64>) -> [Vector3<f64>; 2] {
    let helper = if n.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let t1 = n.cross(&helper).normalize();
    [t1, n.cross(&t1)]
}

/// a = [n; r × n]: contact-normal motion per unit tool twist [v; ω].
pub(crate) fn contact_row(r: &Vector3<f64>, n: &Vector3<f64>) -> Vector6<f64> {
    let m = r.cross(n);
    Vector6::new(n.x, n.y, n.z, m.x, m.y, m.z)
}
