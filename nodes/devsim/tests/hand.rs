//! The hand model that closes devsim's loop: pushed by a stiff wall it settles where the grip
//! spring balances the wall's force, and it never gains energy from its own integration.

use incise_devsim::HandModel;
use nalgebra::Vector3;

#[test]
fn a_pushing_force_moves_the_handle_back_to_the_grip_balance() {
    let hand = Vector3::new(0.0, 0.0, -0.01); // the hand wants 1 cm into a wall at z = 0
    let mut h = HandModel::new(Vector3::zeros());
    let k_wall = 1000.0;
    for _ in 0..5000 {
        let f = Vector3::new(0.0, 0.0, (-h.x.z).max(0.0) * k_wall);
        h.step(&hand, &f, 1e-3);
    }
    // balance: k_grip (hand − x) + k_wall (−x) = 0 → x = k_grip·hand / (k_grip + k_wall)
    let expect = h.stiffness * hand.z / (h.stiffness + k_wall);
    assert!((h.x.z - expect).abs() < 1e-6, "{} vs {expect}", h.x.z);
    assert!(h.v.norm() < 1e-6);
}

#[test]
fn free_motion_loses_energy() {
    let hand = Vector3::zeros();
    let mut h = HandModel::new(Vector3::new(0.02, 0.0, 0.0));
    let e0 = h.energy(&hand);
    let mut worst: f64 = 0.0;
    for _ in 0..2000 {
        h.step(&hand, &Vector3::zeros(), 1e-3);
        worst = worst.max(h.energy(&hand));
    }
    // semi-implicit Euler conserves a nearby energy, not this one exactly: a few % at most
    assert!(worst <= e0 * 1.05, "energy grew: {worst} > {e0}");
    assert!(h.energy(&hand) < 1e-3 * e0);
    assert!(h.x.norm() < 1e-3);
}
