//! `incise volume import`: what a lab has (a label map, a probability map, a CT, several
//! probability maps) into a clean label volume a scene can use.

use anyhow::{anyhow, bail, Context, Result};
use clap::Args;
use incise_fem::import;
use incise_fem::nifti::{self, LabelType};
use incise_fem::volume::LabelVolume;
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Args)]
pub struct ImportArgs {
    /// Input NIfTI volumes (.nii or .nii.gz): one label map, one map to threshold, or several
    /// probability maps for --argmax.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// The label volume to write (.nii or .nii.gz).
    #[arg(short, long)]
    pub output: PathBuf,
    /// One input: voxels with value ≥ T get --label (a probability map, a CT in HU).
    #[arg(long, conflicts_with = "argmax", value_parser = incise_launch::flags::finite, allow_hyphen_values = true)]
    pub threshold: Option<f64>,
    /// The label --threshold gives (≥ 1: 0 is empty space).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
    pub label: u32,
    /// Several inputs (probability maps): each voxel takes the label of the largest map there.
    #[arg(long)]
    pub argmax: bool,
    /// With --argmax: the label of each input, in order (default 1, 2, 3, …).
    #[arg(long, value_delimiter = ',', value_parser = clap::value_parser!(u32).range(1..))]
    pub labels: Vec<u32>,
    /// With --argmax: voxels where every map is below this stay empty.
    #[arg(long, default_value_t = 0.5, value_parser = incise_launch::flags::finite, allow_hyphen_values = true)]
    pub min: f64,
    /// Replace labels: `from:to,…` (to 0 removes; several froms to one to merge).
    #[arg(long, value_delimiter = ',')]
    pub remap: Vec<String>,
    /// Downsample by this factor per axis, each block taking its majority label.
    #[arg(long)]
    pub downsample: Option<usize>,
    /// Crop to the box of the non-empty voxels (plus --margin voxels).
    #[arg(long)]
    pub crop: bool,
    #[arg(long, default_value_t = 1)]
    pub margin: usize,
    /// Keep only the largest 6-connected component of tissue.
    #[arg(long)]
    pub largest_component: bool,
    /// Print the result (per-label counts, dims, spacing, affine) as JSON.
    #[arg(long)]
    pub json: bool,
}

/// The volume's NIfTI affine (voxel centre index → world, mm), as the header will hold it.
fn affine_mm(v: &LabelVolume) -> [[f64; 4]; 3] {
    let half = nalgebra::Vector3::new(v.spacing[0], v.spacing[1], v.spacing[2]) * 0.5;
    let origin = v.frame.to_world(&half) * 1e3;
    let mut a = [[0.0; 4]; 3];
    for r in 0..3 {
        for c in 0..3 {
            a[r][c] = v.frame.rotation[(r, c)] * v.spacing[c] * 1e3;
        }
        a[r][3] = origin[r];
    }
    a
}

pub fn import(a: ImportArgs) -> Result<()> {
    // arguments first, so that a typo fails before a long read
    let mut map = BTreeMap::new();
    for r in &a.remap {
        let (f, t) = r
            .split_once(':')
            .and_then(|(f, t)| Some((f.trim().parse::<u32>().ok()?, t.trim().parse::<u32>().ok()?)))
            .ok_or_else(|| anyhow!("--remap `{r}`: expected from:to (integers)"))?;
        map.insert(f, t);
    }
    if a.downsample == Some(0) {
        bail!("--downsample 0: expected a factor ≥ 1");
    }
    let bar = ProgressBar::new(6);
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}")
            .map_err(|e| anyhow!("progress style: {e}"))?,
    );
    if a.json {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    bar.set_message("reading");
    let mut vol = if a.argmax {
        if a.inputs.len() < 2 {
            bail!("--argmax needs two or more probability maps");
        }
        let labels: Vec<u32> = if a.labels.is_empty() {
            (1..=a.inputs.len() as u32).collect()
        } else {
            a.labels.clone()
        };
        if labels.len() != a.inputs.len() {
            bail!(
                "--labels has {} labels for {} maps",
                labels.len(),
                a.inputs.len()
            );
        }
        let maps = a
            .inputs
            .iter()
            .map(|p| nifti::read_scalar(p).map_err(anyhow::Error::from))
            .collect::<Result<Vec<_>>>()?;
        let mut out = maps[0].empty_labels(&a.inputs[0])?;
        let pairs: Vec<_> = maps.iter().zip(labels.iter().copied()).collect();
        import::argmax(&pairs, a.min, &mut out)
            .with_context(|| format!("{}", a.inputs[0].display()))?;
        out
    } else {
        if a.inputs.len() != 1 {
            bail!(
                "{} inputs: give one (a label map, or --threshold) or use --argmax",
                a.inputs.len()
            );
        }
        match a.threshold {
            Some(t) => {
                let m = nifti::read_scalar(&a.inputs[0])?;
                let mut out = m.empty_labels(&a.inputs[0])?;
                import::threshold(&m, t, a.label, &mut out);
                out
            }
            None => nifti::read(&a.inputs[0])?,
        }
    };
    bar.inc(1);
    bar.set_message("remapping");
    if !map.is_empty() {
        import::remap(&mut vol, &map);
    }
    bar.inc(1);
    bar.set_message("downsampling");
    if let Some(f) = a.downsample {
        vol = import::downsample_majority(&vol, f)?;
    }
    bar.inc(1);
    bar.set_message("largest component");
    let removed = if a.largest_component {
        import::keep_largest_component(&mut vol)
    } else {
        0
    };
    anyhow::ensure!(
        vol.labels.iter().any(|&l| l != 0),
        "no voxel got a label (a --threshold above every value, a --remap to 0?): nothing to write to {}",
        a.output.display()
    );
    bar.inc(1);
    bar.set_message("cropping");
    if a.crop {
        vol = import::crop_to_object(&vol, a.margin)?;
    }
    bar.inc(1);
    bar.set_message("writing");
    let max = vol.labels.iter().copied().max().unwrap_or(0);
    let ty = if max <= u8::MAX as u32 {
        LabelType::U8
    } else if max <= u16::MAX as u32 {
        LabelType::U16
    } else {
        LabelType::I32
    };
    // whole or not at all, and never over one of the inputs
    let inputs: Vec<&std::path::Path> = a.inputs.iter().map(PathBuf::as_path).collect();
    nifti::write_refusing(&a.output, &inputs, &vol, ty)
        .with_context(|| format!("{}", a.output.display()))?;
    bar.finish_and_clear();
    let report = serde_json::json!({
        "output": a.output.display().to_string(),
        "dims": vol.dims,
        "spacing_m": vol.spacing,
        "affine_mm": affine_mm(&vol),
        "label_counts": vol.label_counts(),
        "removed_by_largest_component": removed,
    });
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        eprintln!(
            "{}: {:?} voxels of {:?} mm, labels {:?}{}",
            a.output.display(),
            vol.dims,
            vol.spacing.map(|s| s * 1e3),
            vol.label_counts(),
            if removed > 0 {
                format!("; {removed} voxels outside the largest component removed")
            } else {
                String::new()
            }
        );
    }
    Ok(())
}
