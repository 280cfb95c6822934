//! NIfTI-1 label maps (.nii and .nii.gz): the header is parsed by the `nifti` crate; the voxel
//! data is read here so that truncation, gzip bombs and absurd dimensions are caught with a clear
//! error before any large allocation. Orientation and origin come from the sform, else the
//! qform, else pixdim alone (NIfTI "method 1"); units from `xyzt_units` (unknown = mm).

use crate::error::NiftiError;
use crate::volume::{check_dims, Frame, LabelVolume};
use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use std::io::Read;
use std::path::{Path, PathBuf};

const HEADER: usize = 348;

/// Read a NIfTI-1 label map. Any integer or float voxel type; float values must be integral.
pub fn read(path: &Path) -> Result<LabelVolume, NiftiError> {
    let raw = read_raw(path).map_err(|source| NiftiError::Io {
        path: path.into(),
        source,
    })?;
    parse(path, &raw)
}

/// The file's bytes, within the volume byte bound (a file that is larger is not read past it).
fn read_raw(path: &Path) -> std::io::Result<Vec<u8>> {
    incise_msgs::limits::read_bounded(path, incise_msgs::limits::VOLUME_BYTES)
}

/// A NIfTI volume of real values (a probability map, a CT in HU, an MR intensity) on the same
/// grid and frame conventions as a [`LabelVolume`]; what `incise volume import` starts from.
#[derive(Clone, Debug)]
pub struct ScalarVolume {
    pub dims: [usize; 3],
    pub spacing: [f64; 3],
    pub frame: Frame,
    /// x-fastest, after the header's scl_slope / scl_inter (f64: labels up to u32::MAX stay exact).
    pub values: Vec<f64>,
}

impl ScalarVolume {
    /// An empty label volume on this grid.
    pub fn empty_labels(&self, path: &Path) -> Result<LabelVolume, NiftiError> {
        LabelVolume::new(self.dims, self.spacing, self.frame.clone()).map_err(|source| {
            NiftiError::Volume {
                path: path.into(),
                source,
            }
        })
    }
}

/// Read a NIfTI-1 volume of any scalar type as real values.
pub fn read_scalar(path: &Path) -> Result<ScalarVolume, NiftiError> {
    let raw = read_raw(path).map_err(|source| NiftiError::Io {
        path: path.into(),
        source,
    })?;
    parse_scalar(path, &raw)
}

/// Parse NIfTI-1 bytes (gzip-compressed or not) as a label map; `path` is only used in messages.
pub fn parse(path: &Path, raw: &[u8]) -> Result<LabelVolume, NiftiError> {
    let sv = parse_scalar(path, raw)?;
    let mut vol = sv.empty_labels(path)?;
    for (idx, &v) in sv.values.iter().enumerate() {
        let r = v.round();
        if !(v.is_finite() && v >= 0.0 && (v - r).abs() <= 1e-3 && r <= u32::MAX as f64) {
            let [i, j, k] = vol.coords(idx);
            return Err(NiftiError::NotALabel {
                path: path.into(),
                i,
                j,
                k,
                value: v,
            });
        }
        vol.labels[idx] = r as u32;
    }
    Ok(vol)
}

/// Parse NIfTI-1 bytes (gzip-compressed or not) as real values.
pub fn parse_scalar(path: &Path, raw: &[u8]) -> Result<ScalarVolume, NiftiError> {
    let p = || PathBuf::from(path);
    let gz = raw.len() >= 2 && raw[0] == 0x1f && raw[1] == 0x8b;
    // Header first (bounded read), so the data size is known before decompressing the rest.
    let mut reader: Box<dyn Read> = if gz {
        Box::new(flate2::read::MultiGzDecoder::new(raw))
    } else {
        Box::new(raw)
    };
    let corrupt = |e: std::io::Error| NiftiError::NotNifti {
        path: p(),
        why: format!("gzip stream is corrupt: {e}"),
    };
    let mut head = vec![0u8; 352];
    let got = read_up_to(&mut reader, &mut head).map_err(corrupt)?;
    // A corrupt gzip stream may decode to garbage before its CRC fails: on any error below,
    // decode on (bounded) to tell corruption apart from a bad header.
    let header_result = check_header(path, &head, got);
    if let Err(e) = header_result {
        if gz {
            std::io::copy(&mut (&mut reader).take(1 << 26), &mut std::io::sink())
                .map_err(corrupt)?;
        }
        return Err(e);
    }
    let little = header_result.unwrap();
    let hdr =
        nifti::NiftiHeader::from_reader(&head[..HEADER]).map_err(|e| NiftiError::NotNifti {
            path: p(),
            why: e.to_string(),
        })?;
    let field = |field: &'static str, why: String| NiftiError::Header {
        path: p(),
        field,
        why,
    };

    let dims = header_dims(&hdr, &field)?;
    check_dims(dims).map_err(|source| NiftiError::Volume { path: p(), source })?;

    let (bytes, kind) = data_type(&hdr, &field)?;
    let vox_offset = hdr.vox_offset;
    if !(348.0..1e9).contains(&vox_offset) {
        return Err(field(
            "vox_offset",
            format!("{vox_offset} is not a byte offset ≥ 348"),
        ));
    }
    let offset = vox_offset as usize;
    let n = dims[0] * dims[1] * dims[2];
    let expected = n * bytes;

    // Decompressed, the voxel data must be within the byte bound: checked from the header before
    // any of it is read, so a small .nii.gz that claims gigabytes allocates nothing.
    incise_msgs::limits::VOLUME_BYTES
        .check((offset as u64).saturating_add(expected as u64))
        .map_err(|why| {
            field(
                "dim",
                format!(
                    "the voxel data ({}×{}×{}, {bytes} bytes each) is too large: {why}",
                    dims[0], dims[1], dims[2]
                ),
            )
        })?;
    // Whole file, bounded: never more than the header promises (guards against gzip bombs).
    let mut data = head[..got].to_vec();
    let want = offset + expected;
    if data.len() < want {
        let mut rest = Vec::new();
        (&mut reader)
            .take((want - data.len()) as u64)
            .read_to_end(&mut rest)
            .map_err(corrupt)?;
        data.extend_from_slice(&rest);
    }
    if gz && data.len() >= want {
        // reach the end of the stream so that its CRC is checked (bounded)
        std::io::copy(&mut (&mut reader).take(1 << 26), &mut std::io::sink()).map_err(corrupt)?;
    }
    if data.len() < want {
        return Err(NiftiError::Truncated {
            path: p(),
            offset,
            expected,
            found: data.len().saturating_sub(offset),
        });
    }
    let body = &data[offset..want];

    let (spacing, frame) = spatial_frame(&hdr, &field)?;
    // checks dimensions and spacing as a label volume would
    LabelVolume::new(dims, spacing, frame.clone())
        .map_err(|source| NiftiError::Volume { path: p(), source })?;

    let slope = hdr.scl_slope as f64;
    let inter = hdr.scl_inter as f64;
    let scaled =
        slope != 0.0 && slope.is_finite() && inter.is_finite() && !(slope == 1.0 && inter == 0.0);
    let mut values = Vec::with_capacity(n);
    for idx in 0..n {
        let b = &body[idx * bytes..(idx + 1) * bytes];
        let mut v = kind.value(b, little);
        if scaled {
            v = v * slope + inter;
        }
        values.push(v);
    }
    Ok(ScalarVolume {
        dims,
        spacing,
        frame,
        values,
    })
}

/// A header field's error (the path filled in by the caller).
type FieldError<'a> = &'a dyn Fn(&'static str, String) -> NiftiError;

/// `dim`: up to three spatial dimensions, each ≥ 1 (any further ones must be 1).
fn header_dims(hdr: &nifti::NiftiHeader, field: FieldError) -> Result<[usize; 3], NiftiError> {
    // dim (the crate stores NIfTI's i16 as u16: a negative dimension shows as > 32767)
    let nd = hdr.dim[0] as usize;
    if !(1..=7).contains(&nd) {
        return Err(field(
            "dim[0]",
            format!("{} dimensions; expected 1 to 7", hdr.dim[0] as i16),
        ));
    }
    let mut dims = [1usize; 3];
    for d in 0..nd {
        let v = hdr.dim[d + 1] as i16;
        if v <= 0 {
            return Err(field(
                "dim",
                format!("dim[{}] = {v}: every dimension must be ≥ 1", d + 1),
            ));
        }
        if d < 3 {
            dims[d] = v as usize;
        } else if v != 1 {
            return Err(field(
                "dim",
                format!(
                    "dim[{}] = {v}: a label map has one 3-D volume, this file has more",
                    d + 1
                ),
            ));
        }
    }
    Ok(dims)
}

/// `datatype` and `bitpix`: the scalar type's size in bytes and how to read it.
fn data_type(hdr: &nifti::NiftiHeader, field: FieldError) -> Result<(usize, Kind), NiftiError> {
    let (bytes, kind) = match hdr.datatype {
        2 => (1, Kind::U8),
        256 => (1, Kind::I8),
        4 => (2, Kind::I16),
        512 => (2, Kind::U16),
        8 => (4, Kind::I32),
        768 => (4, Kind::U32),
        1024 => (8, Kind::I64),
        1280 => (8, Kind::U64),
        16 => (4, Kind::F32),
        64 => (8, Kind::F64),
        other => {
            return Err(field(
                "datatype",
                format!("{other} is not a scalar integer or float type a label map can have"),
            ))
        }
    };
    if hdr.bitpix as usize != 8 * bytes {
        return Err(field(
            "bitpix",
            format!(
                "{} does not match datatype {} ({} bits)",
                hdr.bitpix,
                hdr.datatype,
                8 * bytes
            ),
        ));
    }
    Ok((bytes, kind))
}

/// `xyzt_units`, `pixdim` and the orientation: the voxel spacing (m) and the grid's frame.
fn spatial_frame(
    hdr: &nifti::NiftiHeader,
    field: FieldError,
) -> Result<([f64; 3], Frame), NiftiError> {
    let unit = match hdr.xyzt_units & 7 {
        1 => 1.0,
        2 | 0 => 1e-3,
        3 => 1e-6,
        u => {
            return Err(field(
                "xyzt_units",
                format!("spatial unit code {u} is not m (1), mm (2) or µm (3)"),
            ))
        }
    };
    for d in 0..3 {
        let s = hdr.pixdim[d + 1];
        if !(s.is_finite() && s > 0.0) {
            return Err(field(
                "pixdim",
                format!(
                    "pixdim[{}] = {s}: voxel sizes must be finite and > 0",
                    d + 1
                ),
            ));
        }
    }
    let (dir, origin, spacing_mm) = orientation(hdr).map_err(|(f, why)| field(f, why))?;
    let spacing = [
        spacing_mm[0] * unit,
        spacing_mm[1] * unit,
        spacing_mm[2] * unit,
    ];
    // The affine maps voxel *centres*; our grid frame starts at the outer corner of voxel 0.
    let half = Vector3::new(spacing[0], spacing[1], spacing[2]) * 0.5;
    let frame = Frame {
        rotation: dir,
        translation: origin * unit - dir * half,
    };
    Ok((spacing, frame))
}

/// Size and magic of the fixed header; returns whether it is little-endian.
fn check_header(path: &Path, head: &[u8], got: usize) -> Result<bool, NiftiError> {
    let p = || PathBuf::from(path);
    if got < HEADER {
        return Err(NiftiError::NotNifti {
            path: p(),
            why: format!("{got} bytes, shorter than the 348-byte NIfTI-1 header"),
        });
    }
    let little = i32::from_le_bytes(head[0..4].try_into().unwrap()) == 348;
    let big = i32::from_be_bytes(head[0..4].try_into().unwrap()) == 348;
    if !little && !big {
        return Err(NiftiError::NotNifti {
            path: p(),
            why: "sizeof_hdr is not 348".into(),
        });
    }
    let magic = &head[344..348];
    if magic == b"ni1\0" {
        return Err(NiftiError::NotNifti {
            path: p(),
            why: "this is the header of a .hdr/.img pair; convert it to a single .nii file".into(),
        });
    }
    if magic != b"n+1\0" {
        return Err(NiftiError::NotNifti {
            path: p(),
            why: format!("magic is {magic:?}, expected \"n+1\\0\""),
        });
    }
    Ok(little)
}

fn read_up_to(r: &mut dyn Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => break,
            Ok(k) => got += k,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(got)
}

#[derive(Clone, Copy)]
enum Kind {
    U8,
    I8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Kind {
    fn value(self, b: &[u8], little: bool) -> f64 {
        macro_rules! get {
            ($t:ty) => {{
                let a = b.try_into().unwrap();
                (if little {
                    <$t>::from_le_bytes(a)
                } else {
                    <$t>::from_be_bytes(a)
                }) as f64
            }};
        }
        match self {
            Kind::U8 => b[0] as f64,
            Kind::I8 => b[0] as i8 as f64,
            Kind::I16 => get!(i16),
            Kind::U16 => get!(u16),
            Kind::I32 => get!(i32),
            Kind::U32 => get!(u32),
            Kind::I64 => get!(i64),
            Kind::U64 => get!(u64),
            Kind::F32 => get!(f32),
            Kind::F64 => get!(f64),
        }
    }
}

type Orientation = (Matrix3<f64>, Vector3<f64>, [f64; 3]);

/// Direction cosines, origin (of voxel 0's centre) and spacing, all in file units.
fn orientation(h: &nifti::NiftiHeader) -> Result<Orientation, (&'static str, String)> {
    let pix = [h.pixdim[1] as f64, h.pixdim[2] as f64, h.pixdim[3] as f64];
    if h.sform_code > 0 {
        let rows = [h.srow_x, h.srow_y, h.srow_z];
        let mut a = Matrix3::zeros();
        let mut t = Vector3::zeros();
        for r in 0..3 {
            for c in 0..3 {
                a[(r, c)] = rows[r][c] as f64;
            }
            t[r] = rows[r][3] as f64;
        }
        if !(a.iter().all(|v| v.is_finite()) && t.iter().all(|v| v.is_finite())) {
            return Err((
                "srow_x/srow_y/srow_z",
                "the sform has non-finite entries".into(),
            ));
        }
        let mut spacing = [0.0; 3];
        let mut dir = Matrix3::zeros();
        for c in 0..3 {
            let col = a.column(c).into_owned();
            let n = col.norm();
            if !(n > 0.0) {
                return Err((
                    "srow_x/srow_y/srow_z",
                    format!("sform column {c} is zero: the voxel axes are degenerate"),
                ));
            }
            spacing[c] = n;
            dir.set_column(c, &(col / n));
        }
        let ortho = (dir.transpose() * dir - Matrix3::identity()).norm();
        if ortho > 1e-3 {
            // Sheared acquisitions: keep the nearest rotation (or reflection) so elements stay
            // boxes; the shear itself is not modelled. Say so rather than silently resample.
            tracing::warn!("sform has shear ({ortho:.3}); using its nearest orthogonal frame");
            let svd = dir.svd(true, true);
            dir = svd.u.unwrap() * svd.v_t.unwrap();
        }
        return Ok((dir, t, spacing));
    }
    if h.qform_code > 0 {
        let (b, c, d) = (h.quatern_b as f64, h.quatern_c as f64, h.quatern_d as f64);
        if !(b.is_finite() && c.is_finite() && d.is_finite()) {
            return Err(("quatern_b/c/d", "non-finite quaternion".into()));
        }
        let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        let q = UnitQuaternion::from_quaternion(Quaternion::new(a, b, c, d));
        let mut dir = q.to_rotation_matrix().into_inner();
        let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let col = dir.column(2) * qfac;
        dir.set_column(2, &col);
        let t = Vector3::new(h.quatern_x as f64, h.quatern_y as f64, h.quatern_z as f64);
        if !t.iter().all(|v| v.is_finite()) {
            return Err(("qoffset_x/y/z", "non-finite qform offset".into()));
        }
        return Ok((dir, t, pix));
    }
    Ok((Matrix3::identity(), Vector3::zeros(), pix))
}

/// NIfTI datatype to write labels as.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LabelType {
    U8,
    I16,
    U16,
    I32,
    F32,
    F64,
}

/// Serialise a label volume as NIfTI-1 (little endian, sform and qform both set, metres written
/// as mm). Used by `volume import` and by tests, independently of the reader's header parser.
pub fn to_bytes(vol: &LabelVolume, ty: LabelType) -> Vec<u8> {
    let (code, bytes): (i16, usize) = match ty {
        LabelType::U8 => (2, 1),
        LabelType::I16 => (4, 2),
        LabelType::U16 => (512, 2),
        LabelType::I32 => (8, 4),
        LabelType::F32 => (16, 4),
        LabelType::F64 => (64, 8),
    };
    let mut h = vec![0u8; 352];
    let put_i16 =
        |h: &mut Vec<u8>, at: usize, v: i16| h[at..at + 2].copy_from_slice(&v.to_le_bytes());
    let put_f32 =
        |h: &mut Vec<u8>, at: usize, v: f32| h[at..at + 4].copy_from_slice(&v.to_le_bytes());
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    put_i16(&mut h, 40, 3);
    for d in 0..3 {
        put_i16(&mut h, 42 + 2 * d, vol.dims[d] as i16);
    }
    for d in 3..7 {
        put_i16(&mut h, 42 + 2 * d, 1);
    }
    put_i16(&mut h, 70, code);
    put_i16(&mut h, 72, (8 * bytes) as i16);
    let dir = vol.frame.rotation;
    let qfac: f32 = if dir.determinant() < 0.0 { -1.0 } else { 1.0 };
    put_f32(&mut h, 76, qfac);
    for d in 0..3 {
        put_f32(&mut h, 80 + 4 * d, (vol.spacing[d] * 1e3) as f32);
    }
    put_f32(&mut h, 108, 352.0);
    put_f32(&mut h, 112, 1.0);
    h[123] = 2; // mm
    put_i16(&mut h, 252, 2); // qform: aligned anatomical
    put_i16(&mut h, 254, 2); // sform
    let half = Vector3::new(vol.spacing[0], vol.spacing[1], vol.spacing[2]) * 0.5;
    let origin = (vol.frame.translation + dir * half) * 1e3;
    let mut rq = dir;
    if qfac < 0.0 {
        let c = rq.column(2) * -1.0;
        rq.set_column(2, &c);
    }
    let q = UnitQuaternion::from_matrix(&rq);
    let q = if q.w < 0.0 {
        UnitQuaternion::new_unchecked(-q.into_inner())
    } else {
        q
    };
    put_f32(&mut h, 256, q.i as f32);
    put_f32(&mut h, 260, q.j as f32);
    put_f32(&mut h, 264, q.k as f32);
    for r in 0..3 {
        put_f32(&mut h, 268 + 4 * r, origin[r] as f32);
        for c in 0..3 {
            put_f32(
                &mut h,
                280 + 16 * r + 4 * c,
                (dir[(r, c)] * vol.spacing[c] * 1e3) as f32,
            );
        }
        put_f32(&mut h, 280 + 16 * r + 12, origin[r] as f32);
    }
    h[344..348].copy_from_slice(b"n+1\0");
    let mut out = h;
    out.reserve(vol.labels.len() * bytes);
    for &l in &vol.labels {
        match ty {
            LabelType::U8 => out.push(l as u8),
            LabelType::I16 => out.extend_from_slice(&(l as i16).to_le_bytes()),
            LabelType::U16 => out.extend_from_slice(&(l as u16).to_le_bytes()),
            LabelType::I32 => out.extend_from_slice(&(l as i32).to_le_bytes()),
            LabelType::F32 => out.extend_from_slice(&(l as f32).to_le_bytes()),
            LabelType::F64 => out.extend_from_slice(&(l as f64).to_le_bytes()),
        }
    }
    out
}

/// Write a label volume; gzip-compressed when the path ends in `.gz`.
pub fn write(path: &Path, vol: &LabelVolume, ty: LabelType) -> std::io::Result<()> {
    write_refusing(path, &[], vol, ty)
}

/// [`write`], whole or not at all, refusing an output that is one of `inputs`.
pub fn write_refusing(
    path: &Path,
    inputs: &[&Path],
    vol: &LabelVolume,
    ty: LabelType,
) -> std::io::Result<()> {
    let bytes = to_bytes(vol, ty);
    let gz = path.extension().is_some_and(|e| e == "gz");
    incise_msgs::output::write_whole(path, inputs, |w| {
        if gz {
            let mut enc = flate2::write::GzEncoder::new(w, flate2::Compression::default());
            std::io::Write::write_all(&mut enc, &bytes)?;
            enc.finish().map(|_| ())
        } else {
            w.write_all(&bytes)
        }
    })
}
