//! The scene file's sections checked and turned into the scene's parts: `[volume]`, `[grid]`,
//! `[[material]]`, `[[fixed]]`, `[solver]`, `[[cut]]`, `[collision]` (the tools are in
//! [`super::tools`]). Each bad value is an error naming its key and line.

use super::file::*;
use super::*;

/// `[volume]`: a NIfTI file (relative to `base`) or a phantom with its size and voxel size.
pub(super) fn parse_volume(
    cx: &Ctx,
    v: &VolumeSection,
    base: &Path,
) -> Result<LabelVolume, SceneError> {
    let (path, src) = (cx.path, cx.src);
    let volume = match (&v.nifti, &v.phantom) {
        (Some(_), Some(p)) => return cx.err(p.span(), "volume.phantom", "give either `nifti` or `phantom`, not both"),
        (None, None) => {
            return Err(SceneError::Field {
                path: path.into(),
                line: cx.line(src.find("[volume]").map(|s| s..s).unwrap_or(0..0)),
                field: "volume".into(),
                why: "needs `nifti = \"file.nii.gz\"` or `phantom = \"box\"|\"sphere\"|\"u-tube\"|\"liver\"|\"breast\"`".into(),
            })
        }
        (Some(n), None) => {
            for (name, span) in [("size", v.size.as_ref().map(|s| s.span())), ("voxel_size", v.voxel_size.as_ref().map(|s| s.span()))] {
                if let Some(span) = span {
                    return cx.err(span, &format!("volume.{name}"), "applies to phantoms only: a NIfTI file brings its own (never resampled silently)");
                }
            }
            let p = base.join(n.get_ref());
            let vol = nifti::read(&p)?;
            vol.has_tissue()
                .map_err(|source| SceneError::Volume { path: p.clone(), source })?;
            vol
        }
        (None, Some(ph)) => {
            let name = ph.get_ref().as_str();
            let Some((dsize, dvox)) = phantom::defaults(name) else {
                return cx.err(ph.span(), "volume.phantom", VolumeError::UnknownPhantom(name.into()).to_string());
            };
            let size = match &v.size {
                None => dsize,
                Some(s) => {
                    let a = s.get_ref();
                    if a.len() != 3 || a.iter().any(|&d| d < 1) {
                        return cx.err(s.span(), "volume.size", format!("{a:?}: expected [nx, ny, nz] with every entry ≥ 1 (voxels)"));
                    }
                    [a[0] as usize, a[1] as usize, a[2] as usize]
                }
            };
            let voxel = match &v.voxel_size {
                None => dvox,
                Some(s) => match vec3_or_scalar(s.get_ref()) {
                    Some(x) if x.iter().all(|c| c.is_finite() && *c > 0.0) => x,
                    _ => return cx.err(s.span(), "volume.voxel_size", format!("{}: expected a length > 0 in metres, or [dx, dy, dz]", s.get_ref())),
                },
            };
            let span = v.size.as_ref().map(|s| s.span()).unwrap_or(ph.span());
            match phantom::build(name, size, voxel) {
                Ok(vol) => vol,
                Err(e) => return cx.err(span, "volume.size", e.to_string()),
            }
        }
    };

    Ok(volume)
}

/// `[grid]`: the number of levels of the branched grid.
pub(super) fn parse_levels(cx: &Ctx, g: &GridSection) -> Result<u32, SceneError> {
    let levels = match &g.levels {
        None => 3,
        Some(l) => {
            let n = *l.get_ref();
            if !(0..=10).contains(&n) {
                return cx.err(l.span(), "grid.levels", format!("{n}: expected 0 to 10"));
            }
            n as u32
        }
    };

    Ok(levels)
}

/// The largest Young's modulus a material may have, Pa (diamond is 1.2e12).
pub const MAX_YOUNG_MODULUS: f64 = 1e13;
/// The largest density, kg/m³ (osmium is 22,590).
pub const MAX_DENSITY: f64 = 1e5;
/// The largest gravity magnitude, m/s² (100 g: a centrifuge is the most a tissue model meets).
pub const MAX_GRAVITY: f64 = 1e3;

/// `[default_material]` and `[[material]]`: each label's elasticity and density.
pub(super) fn parse_materials(cx: &Ctx, file: &SceneFile) -> Result<Materials, SceneError> {
    let mut materials = Materials {
        list: Vec::new(),
        by_label: BTreeMap::new(),
        default: 0,
    };
    let check_material = |idx: &str,
                          e: &Spanned<f64>,
                          nu: &Spanned<f64>,
                          rho: &Spanned<f64>|
     -> Result<(), SceneError> {
        let (ev, nuv, rhov) = (*e.get_ref(), *nu.get_ref(), *rho.get_ref());
        // Bounds that keep the stiffness matrices finite and mean a material: brain is ~1 kPa,
        // bone ~20 GPa, diamond ~1.2 TPa; the densest element is 22,590 kg/m³.
        if !(ev.is_finite() && ev > 0.0 && ev <= MAX_YOUNG_MODULUS) {
            return cx.err(
                e.span(),
                &format!("{idx}.young_modulus"),
                format!("{ev:?}: expected a modulus > 0 and ≤ {MAX_YOUNG_MODULUS:e} Pa"),
            );
        }
        if !(nuv.is_finite() && nuv > -1.0 && nuv < 0.5) {
            return cx.err(
                nu.span(),
                &format!("{idx}.poisson_ratio"),
                format!("{nuv}: expected a value in (−1, 0.5)"),
            );
        }
        if !(rhov.is_finite() && rhov > 0.0 && rhov <= MAX_DENSITY) {
            return cx.err(
                rho.span(),
                &format!("{idx}.density"),
                format!("{rhov:?}: expected a density > 0 and ≤ {MAX_DENSITY:e} kg/m³"),
            );
        }
        Ok(())
    };
    match &file.default_material {
        Some(d) => {
            check_material(
                "default_material",
                &d.young_modulus,
                &d.poisson_ratio,
                &d.density,
            )?;
            materials.list.push(Material {
                name: d.name.clone().unwrap_or_else(|| "default".into()),
                young_modulus: *d.young_modulus.get_ref(),
                poisson_ratio: *d.poisson_ratio.get_ref(),
                density: *d.density.get_ref(),
            });
        }
        None => materials.list.push(Material::default_tissue()),
    }
    for (i, m) in file.material.iter().enumerate() {
        let idx = format!("material[{i}]");
        let label = *m.label.get_ref();
        if !(1..=u32::MAX as i64).contains(&label) {
            return cx.err(
                m.label.span(),
                &format!("{idx}.label"),
                format!("{label}: labels are integers ≥ 1 (0 is empty space)"),
            );
        }
        if materials.by_label.contains_key(&(label as u32)) {
            return cx.err(
                m.label.span(),
                &format!("{idx}.label"),
                format!("label {label} is given a material twice"),
            );
        }
        check_material(&idx, &m.young_modulus, &m.poisson_ratio, &m.density)?;
        materials.list.push(Material {
            name: m.name.clone().unwrap_or_else(|| format!("label {label}")),
            young_modulus: *m.young_modulus.get_ref(),
            poisson_ratio: *m.poisson_ratio.get_ref(),
            density: *m.density.get_ref(),
        });
        materials
            .by_label
            .insert(label as u32, (materials.list.len() - 1) as u16);
    }

    Ok(materials)
}

/// `[[fixed]]`: clamped regions (a box or a label), each with its span for line numbers.
pub(super) fn parse_fixed(
    cx: &Ctx,
    sections: &[FixedSection],
) -> Result<Vec<(FixedRegion, std::ops::Range<usize>)>, SceneError> {
    let mut fixed = Vec::new();
    for (i, f) in sections.iter().enumerate() {
        let idx = format!("fixed[{i}]");
        match (&f.bbox, &f.label) {
            (Some(b), None) => {
                let bs = b.get_ref();
                let ok = bs.min.iter().chain(&bs.max).all(|c| c.is_finite())
                    && (0..3).all(|d| bs.min[d] <= bs.max[d]);
                if !ok {
                    return cx.err(
                        b.span(),
                        &format!("{idx}.box"),
                        "expected finite min ≤ max on every axis (m)",
                    );
                }
                fixed.push((
                    FixedRegion::Box {
                        min: Vector3::from(bs.min),
                        max: Vector3::from(bs.max),
                    },
                    b.span(),
                ));
            }
            (None, Some(l)) => {
                let n = *l.get_ref();
                if !(1..=u32::MAX as i64).contains(&n) {
                    return cx.err(
                        l.span(),
                        &format!("{idx}.label"),
                        format!("{n}: labels are integers ≥ 1"),
                    );
                }
                fixed.push((FixedRegion::Label(n as u32), l.span()));
            }
            _ => {
                let span = f
                    .bbox
                    .as_ref()
                    .map(|b| b.span())
                    .or(f.label.as_ref().map(|l| l.span()))
                    .unwrap_or(0..0);
                return cx.err(
                    span,
                    &idx,
                    "give exactly one of `box = { min = [..], max = [..] }` or `label = n`",
                );
            }
        }
    }

    Ok(fixed)
}

/// `[solver]`: the time step, damping, tolerance, gravity, method and iteration limits.
pub(super) fn parse_solver(cx: &Ctx, s: &SolverSection) -> Result<SolverParams, SceneError> {
    let mut solver = SolverParams::default();
    let pos = |x: &Option<Spanned<f64>>,
               name: &str,
               allow_zero: bool|
     -> Result<Option<f64>, SceneError> {
        match x {
            None => Ok(None),
            Some(v) => {
                let f = *v.get_ref();
                if f.is_finite() && (f > 0.0 || (allow_zero && f == 0.0)) {
                    Ok(Some(f))
                } else {
                    cx.err(
                        v.span(),
                        &format!("solver.{name}"),
                        format!(
                            "{f}: expected a finite value {}",
                            if allow_zero { "≥ 0" } else { "> 0" }
                        ),
                    )
                }
            }
        }
    };
    if let Some(dt) = pos(&s.dt, "dt", false)? {
        solver.dt = dt;
    }
    if let Some(a) = pos(&s.rayleigh_mass, "rayleigh_mass", true)? {
        solver.rayleigh_mass = a;
    }
    if let Some(b) = pos(&s.rayleigh_stiffness, "rayleigh_stiffness", true)? {
        solver.rayleigh_stiffness = b;
    }
    if let Some(t) = pos(&s.tolerance, "tolerance", false)? {
        solver.tolerance = t;
    }
    if let Some(g) = &s.gravity {
        match g.get_ref() {
            toml::Value::Float(_) | toml::Value::Integer(_) => {
                let m = vec3_or_scalar(g.get_ref()).unwrap()[0];
                if !(m.is_finite() && m.abs() <= MAX_GRAVITY) {
                    return cx.err(
                        g.span(),
                        "solver.gravity",
                        format!("{m:?}: expected a magnitude ≤ {MAX_GRAVITY:e} m/s² (100 g)"),
                    );
                }
                solver.gravity = Vector3::new(0.0, 0.0, -m.abs());
            }
            other => match vec3_or_scalar(other) {
                Some(v) if v.iter().all(|c| c.is_finite()) => {
                    let g3 = Vector3::from(v);
                    // (a component over the bound first: the norm of 1e160 overflows)
                    if g3.amax() > MAX_GRAVITY || g3.norm() > MAX_GRAVITY {
                        return cx.err(
                            g.span(),
                            "solver.gravity",
                            format!("{v:?} m/s²: expected |g| ≤ {MAX_GRAVITY:e} m/s² (100 g)"),
                        );
                    }
                    solver.gravity = g3
                }
                _ => {
                    return cx.err(
                        g.span(),
                        "solver.gravity",
                        format!("{other}: expected [gx, gy, gz] (m/s²) or a magnitude along −z"),
                    )
                }
            },
        }
    }
    if let Some(m) = &s.method {
        solver.method = match m.get_ref().parse::<Method>() {
            Ok(method) => method,
            Err(why) => return cx.err(m.span(), "solver.method", why),
        };
    }
    for (field, value, target) in [
        (
            "max_iterations",
            &s.max_iterations,
            &mut solver.max_iterations,
        ),
        (
            "refactor_iterations",
            &s.refactor_iterations,
            &mut solver.refactor_iterations,
        ),
    ] {
        if let Some(v) = value {
            let key = format!("solver.{field}");
            *target = int_in(cx, v, &key, 1..=1_000_000, "1 to 1000000")? as usize;
        }
    }
    if let Some(v) = &s.compliance_every {
        let why = "0 (never: the penalty stiffness alone) to 1000000 steps";
        solver.compliance_every =
            int_in(cx, v, "solver.compliance_every", 0..=1_000_000, why)? as u64;
    }

    Ok(solver)
}

/// A `[[cut]]` box: its world corners (min, max), m.
pub(super) type CutBox = (Vector3<f64>, Vector3<f64>);

/// `[cutting] min_fragment_voxels` (default 0: none dropped).
pub(super) fn parse_min_fragment(
    cx: &Ctx,
    c: &super::file::CuttingSection,
) -> Result<u32, SceneError> {
    match &c.min_fragment_voxels {
        None => Ok(0),
        Some(r) => {
            let why = "a voxel count from 0 (keep every fragment) to 1000000";
            Ok(int_in(cx, r, "cutting.min_fragment_voxels", 0..=1_000_000, why)? as u32)
        }
    }
}

/// The integer at `key` if it lies in `range`, else the error "N: expected `expected`" at it.
fn int_in(
    cx: &Ctx,
    v: &Spanned<i64>,
    key: &str,
    range: std::ops::RangeInclusive<i64>,
    expected: &str,
) -> Result<i64, SceneError> {
    let n = *v.get_ref();
    if !range.contains(&n) {
        return cx.err(v.span(), key, format!("{n}: expected {expected}"));
    }
    Ok(n)
}

/// `[cutting] mode` and `refine_to` (None: no refinement).
pub(super) fn parse_cutting(
    cx: &Ctx,
    c: &super::file::CuttingSection,
    levels: u32,
) -> Result<(crate::cut::CutMode, Option<u32>), SceneError> {
    let mode = match &c.mode {
        None => crate::cut::CutMode::default(),
        Some(m) => m
            .get_ref()
            .parse()
            .or_else(|why: String| cx.err(m.span(), "cutting.mode", why))?,
    };
    let refine_to = match &c.refine_to {
        None => None,
        Some(r) => {
            let v = *r.get_ref();
            if !(0..=levels as i64).contains(&v) {
                return cx.err(
                    r.span(),
                    "cutting.refine_to",
                    format!("{v}: expected a level from 0 (the voxels) to {levels} (grid.levels: no refinement)"),
                );
            }
            Some(v as u32)
        }
    };
    Ok((mode, refine_to))
}

/// `[[cut]]`: boxes cut before the first step (each must cut something): in `remove` mode the
/// voxels whose centres they hold go, in `separate` mode the faces across the box's mid-plane
/// (across its thinnest extent) are severed.
pub(super) fn parse_cuts(
    cx: &Ctx,
    sections: &[CutSection],
    volume: &LabelVolume,
    mode: crate::cut::CutMode,
) -> Result<Vec<CutBox>, SceneError> {
    let mut cuts = Vec::new();
    for (i, c) in sections.iter().enumerate() {
        let bs = c.bbox.get_ref();
        let ok = bs.min.iter().chain(&bs.max).all(|c| c.is_finite())
            && (0..3).all(|d| bs.min[d] <= bs.max[d]);
        let (lo, hi) = (Vector3::from(bs.min), Vector3::from(bs.max));
        if !ok {
            return cx.err(
                c.bbox.span(),
                &format!("cut[{i}].box"),
                "expected finite min ≤ max on every axis (m)",
            );
        }
        let empty = match mode {
            crate::cut::CutMode::Remove => cut_voxels(volume, lo, hi).next().is_none(),
            crate::cut::CutMode::Separate => super::cut_faces(volume, lo, hi).is_empty(),
        };
        if empty {
            return cx.err(
                c.bbox.span(),
                &format!("cut[{i}].box"),
                match mode {
                    crate::cut::CutMode::Remove => "holds no voxel centre of the material: it would cut nothing",
                    crate::cut::CutMode::Separate => "its mid-plane (across its thinnest extent) crosses no face between two voxels of the material: it would cut nothing",
                },
            );
        }
        cuts.push((lo, hi));
    }
    Ok(cuts)
}

pub(super) fn parse_collision(
    cx: &Ctx,
    c: &CollisionSection,
    volume: &LabelVolume,
    tool: Option<&Tool>,
) -> Result<crate::collide::LdiParams, SceneError> {
    let positive = |v: &Spanned<f64>, key: &str, unit: &str| -> Result<f64, SceneError> {
        let x = *v.get_ref();
        if x.is_finite() && x > 0.0 {
            Ok(x)
        } else {
            cx.err(
                v.span(),
                &format!("collision.{key}"),
                format!("{x}: expected a finite value > 0 ({unit})"),
            )
        }
    };
    let d = default_collision(volume, tool);
    let pixel = match &c.pixel {
        Some(p) => positive(p, "pixel", "m")?,
        None => d.pixel,
    };
    let stiffness = match &c.stiffness {
        Some(k) => positive(k, "stiffness", "Pa/m")?,
        None => d.stiffness,
    };
    let max_layers = match &c.max_layers {
        None => d.max_layers,
        Some(m) => {
            let n = *m.get_ref();
            if !(2..=64).contains(&n) {
                return cx.err(
                    m.span(),
                    "collision.max_layers",
                    format!("{n}: expected 2 to 64 (the GPU path holds 64 per ray)"),
                );
            }
            n as u32
        }
    };
    Ok(crate::collide::LdiParams {
        pixel,
        max_layers,
        stiffness,
    })
}

pub(super) fn vec3_or_scalar(v: &toml::Value) -> Option<[f64; 3]> {
    let num = |v: &toml::Value| match v {
        toml::Value::Float(f) => Some(*f),
        toml::Value::Integer(i) => Some(*i as f64),
        _ => None,
    };
    match v {
        toml::Value::Array(a) if a.len() == 3 => Some([num(&a[0])?, num(&a[1])?, num(&a[2])?]),
        other => num(other).map(|s| [s; 3]),
    }
}
