//! `ros2msg` schemas as rosbag2 writes them: the type's `.msg` text, then each type it uses
//! (recursively, once each) after a line of 80 `=` and `MSG: package/Type`.

use std::collections::BTreeSet;

/// Standard ROS 2 types the recorder may embed (Humble and later), by `package/Type`.
const STANDARD: &[(&str, &str)] = &[
    ("builtin_interfaces/Time", "int32 sec\nuint32 nanosec\n"),
    (
        "std_msgs/Header",
        "builtin_interfaces/Time stamp\nstring frame_id\n",
    ),
    ("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    (
        "geometry_msgs/Quaternion",
        "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
    ),
    (
        "geometry_msgs/Pose",
        "Point position\nQuaternion orientation\n",
    ),
    (
        "geometry_msgs/PoseStamped",
        "std_msgs/Header header\nPose pose\n",
    ),
    ("geometry_msgs/Wrench", "Vector3 force\nVector3 torque\n"),
    (
        "geometry_msgs/WrenchStamped",
        "std_msgs/Header header\nWrench wrench\n",
    ),
    (
        "geometry_msgs/Transform",
        "Vector3 translation\nQuaternion rotation\n",
    ),
    (
        "geometry_msgs/TransformStamped",
        "std_msgs/Header header\nstring child_frame_id\nTransform transform\n",
    ),
    (
        "tf2_msgs/TFMessage",
        "geometry_msgs/TransformStamped[] transforms\n",
    ),
    (
        "omni_msgs/OmniFeedback",
        "geometry_msgs/Vector3 force\ngeometry_msgs/Vector3 position\n",
    ),
    (
        "std_msgs/MultiArrayDimension",
        "string label\nuint32 size\nuint32 stride\n",
    ),
    (
        "std_msgs/MultiArrayLayout",
        "MultiArrayDimension[] dim\nuint32 data_offset\n",
    ),
    (
        "std_msgs/Float64MultiArray",
        "MultiArrayLayout layout\nfloat64[] data\n",
    ),
    ("diagnostic_msgs/KeyValue", "string key\nstring value\n"),
    ("builtin_interfaces/Duration", "int32 sec\nuint32 nanosec\n"),
    (
        "std_msgs/ColorRGBA",
        "float32 r\nfloat32 g\nfloat32 b\nfloat32 a\n",
    ),
    (
        "sensor_msgs/CompressedImage",
        "std_msgs/Header header\nstring format\nuint8[] data\n",
    ),
    ("visualization_msgs/UVCoordinate", "float32 u\nfloat32 v\n"),
    (
        "visualization_msgs/MeshFile",
        "string filename\nuint8[] data\n",
    ),
    // Humble and later (the texture, UV and mesh-file fields), as incise_msgs::ros::Marker
    (
        "visualization_msgs/Marker",
        "int32 ARROW=0\nint32 CUBE=1\nint32 SPHERE=2\nint32 CYLINDER=3\nint32 LINE_STRIP=4\nint32 LINE_LIST=5\nint32 CUBE_LIST=6\nint32 SPHERE_LIST=7\nint32 POINTS=8\nint32 TEXT_VIEW_FACING=9\nint32 MESH_RESOURCE=10\nint32 TRIANGLE_LIST=11\nint32 ADD=0\nint32 MODIFY=0\nint32 DELETE=2\nint32 DELETEALL=3\nstd_msgs/Header header\nstring ns\nint32 id\nint32 type\nint32 action\ngeometry_msgs/Pose pose\ngeometry_msgs/Vector3 scale\nstd_msgs/ColorRGBA color\nbuiltin_interfaces/Duration lifetime\nbool frame_locked\ngeometry_msgs/Point[] points\nstd_msgs/ColorRGBA[] colors\nstring texture_resource\nsensor_msgs/CompressedImage texture\nUVCoordinate[] uv_coordinates\nstring text\nstring mesh_resource\nMeshFile mesh_file\nbool mesh_use_embedded_materials\n",
    ),
    ("visualization_msgs/MarkerArray", "Marker[] markers\n"),
    (
        "diagnostic_msgs/DiagnosticStatus",
        "byte OK=0\nbyte WARN=1\nbyte ERROR=2\nbyte STALE=3\nbyte level\nstring name\nstring message\nstring hardware_id\nKeyValue[] values\n",
    ),
    (
        "diagnostic_msgs/DiagnosticArray",
        "std_msgs/Header header\nDiagnosticStatus[] status\n",
    ),
];

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
];

/// The `.msg` text of `package/Type` (incise_msgs from the shipped files, else the standard set).
pub fn msg_text(full: &str) -> Option<&'static str> {
    if let Some(t) = full.strip_prefix("incise_msgs/") {
        return incise_msgs::ros::MSG_TEXTS
            .iter()
            .find(|(n, _)| *n == t)
            .map(|(_, text)| *text);
    }
    STANDARD.iter().find(|(n, _)| *n == full).map(|(_, t)| *t)
}

/// The complex types a `.msg` text uses, as `package/Type` (a bare name is in `package`).
fn dependencies(text: &str, package: &str) -> Vec<String> {
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        let Some(ty) = line.split_whitespace().next() else {
            continue;
        };
        if line.split_whitespace().count() < 2 {
            continue;
        }
        // strip array suffixes and string bounds
        let base = ty.split('[').next().unwrap_or(ty);
        let base = base.split("<=").next().unwrap_or(base);
        if PRIMITIVES.contains(&base) {
            continue;
        }
        let full = if base.contains('/') {
            base.replace("/msg/", "/")
        } else if base == "Header" {
            "std_msgs/Header".into()
        } else {
            format!("{package}/{base}")
        };
        out.push(full);
    }
    out
}

#[derive(Debug, thiserror::Error)]
#[error("no .msg text for `{0}` (used by `{1}`)")]
pub struct UnknownType(pub String, pub String);

/// The schema data for `package/msg/Type` (or `package/Type`).
pub fn ros2msg(full: &str) -> Result<String, UnknownType> {
    let full = full.replace("/msg/", "/");
    let text = msg_text(&full).ok_or_else(|| UnknownType(full.clone(), full.clone()))?;
    let mut out = text.trim_end().to_string();
    out.push('\n');
    let mut seen = BTreeSet::new();
    let mut stack: Vec<(String, String)> = dependencies(text, package_of(&full))
        .into_iter()
        .rev()
        .map(|d| (d, full.clone()))
        .collect();
    while let Some((dep, user)) = stack.pop() {
        if !seen.insert(dep.clone()) {
            continue;
        }
        let t = msg_text(&dep).ok_or_else(|| UnknownType(dep.clone(), user.clone()))?;
        out.push_str(&"=".repeat(80));
        out.push_str(&format!("\nMSG: {dep}\n"));
        out.push_str(t.trim_end());
        out.push('\n');
        for d in dependencies(t, package_of(&dep)).into_iter().rev() {
            stack.push((d, dep.clone()));
        }
    }
    Ok(out)
}

fn package_of(full: &str) -> &str {
    full.split('/').next().unwrap_or("")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_stamped_embeds_each_dependency_once() {
        let s = ros2msg("geometry_msgs/msg/PoseStamped").unwrap();
        assert!(s.starts_with("std_msgs/Header header\nPose pose\n"));
        for dep in [
            "std_msgs/Header",
            "builtin_interfaces/Time",
            "geometry_msgs/Pose",
            "geometry_msgs/Point",
            "geometry_msgs/Quaternion",
        ] {
            assert_eq!(
                s.matches(&format!("MSG: {dep}\n")).count(),
                1,
                "{dep} in\n{s}"
            );
        }
        assert_eq!(s.matches(&"=".repeat(80)).count(), 5);
    }

    #[test]
    fn incise_types_resolve_within_the_package() {
        let s = ros2msg("incise_msgs/msg/ContactModel").unwrap();
        assert!(s.contains("MSG: incise_msgs/ContactPoint\n"));
        let s = ros2msg("incise_msgs/msg/Surface").unwrap();
        assert!(s.contains("MSG: incise_msgs/SurfaceTriangle\n"));
        assert!(
            ros2msg("incise_msgs/msg/ToolPose")
                .unwrap()
                .matches("MSG:")
                .count()
                == 0
        );
        let e = ros2msg("nope_msgs/msg/Nope").unwrap_err();
        assert!(e.to_string().contains("nope_msgs/Nope"));
    }
}
