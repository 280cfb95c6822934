//! incise-fuzz: bounded mutation fuzzing of every reader a user's file reaches — NIfTI volumes,
//! scene TOML, tool paths, MCAP bags, CDR messages — with two properties checked on every input:
//!
//! * the reader never panics, and a rejection names the input (`fuzz.nii: …`);
//! * it never allocates past its stated bound ([`Target::bound`], from `incise_msgs::limits`
//!   and the readers' own guards), measured by a counting allocator ([`alloc::Counting`]).
//!
//! Mutation is byte-level (bit flips, interesting values, truncation, insertion, splicing) and,
//! for text, token-level, starting from the seed corpus in `fuzz/corpus/<target>/` and from
//! every accepted mutant (so that the search goes on from inputs that parse). No coverage
//! feedback: cargo-fuzz needs a nightly compiler, which CI does not have. `incise-fuzz` runs a
//! campaign from the command line; the tests run each target for `INCISE_FUZZ_SECS`.

pub mod alloc;
pub mod seeds;

use incise_msgs::{ros, shm};
use rand::{Rng, SeedableRng};
use std::path::Path;
use std::time::{Duration, Instant};

/// The readers fuzzed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    Nifti,
    Scene,
    ToolPath,
    Mcap,
    Cdr,
}

pub const TARGETS: [Target; 5] = [
    Target::Nifti,
    Target::Scene,
    Target::ToolPath,
    Target::Mcap,
    Target::Cdr,
];

/// The bounds a campaign runs under (small, so that a reader that honours them stays fast and
/// one that does not is caught): `INCISE_MAX_VOXELS` and `INCISE_MAX_VOLUME_BYTES`.
pub const FUZZ_VOXELS: u64 = 1 << 20;
pub const FUZZ_VOLUME_BYTES: u64 = 16 << 20;
/// Larger phantoms are parsed but not built into a simulation (build time, not memory).
const BUILD_VOXELS: usize = 4096;

/// What one input did.
#[derive(Debug)]
pub enum Outcome {
    Accepted,
    /// A clear error: the message.
    Rejected(String),
    /// A property failed: what.
    Failed(String),
}

impl Target {
    pub fn name(self) -> &'static str {
        match self {
            Target::Nifti => "nifti",
            Target::Scene => "scene",
            Target::ToolPath => "tool_path",
            Target::Mcap => "mcap",
            Target::Cdr => "cdr",
        }
    }

    /// Whether inputs are text (token mutation as well as bytes).
    fn text(self) -> bool {
        matches!(self, Target::Scene | Target::ToolPath)
    }

    /// The most an input of `len` bytes may make the reader allocate at once, bytes:
    /// NIfTI — the decompressed data within the byte bound, plus 8 + 4 bytes per voxel (values
    /// and labels) within the voxel bound; scene — a phantom within the voxel bound (4 bytes a
    /// voxel) and a small simulation; MCAP — one chunk decompressed (at most 1,024 × its
    /// compressed size + 1 MiB, the reader's guard); tool path and CDR — proportional to the
    /// input. Each has 8 MiB + 64 × the input for the parser's own structures.
    pub fn bound(self, len: usize) -> u64 {
        let base = (8 << 20) + 64 * len as u64;
        base + match self {
            Target::Nifti => FUZZ_VOLUME_BYTES + 12 * FUZZ_VOXELS,
            Target::Scene => 4 * FUZZ_VOXELS + (64 << 20),
            Target::ToolPath | Target::Cdr => 0,
            Target::Mcap => 1024 * len as u64 + (1 << 20),
        }
    }

    /// Run the reader on one input.
    pub fn run(self, input: &[u8]) -> Outcome {
        match self {
            Target::Nifti => {
                let p = Path::new("fuzz.nii");
                match incise_fem::nifti::parse(p, input) {
                    Ok(v) if v.labels.len() == v.dims.iter().product::<usize>() => {
                        Outcome::Accepted
                    }
                    Ok(v) => {
                        Outcome::Failed(format!("{} labels for dims {:?}", v.labels.len(), v.dims))
                    }
                    Err(e) => named(e.to_string(), "fuzz.nii"),
                }
            }
            Target::Scene => {
                let src = String::from_utf8_lossy(input);
                let r = incise_fem::Scene::parse(
                    &src,
                    Path::new("fuzz.toml"),
                    Path::new("/nonexistent"),
                );
                match r {
                    Ok(sc) => {
                        if sc.volume.labels.len() <= BUILD_VOXELS {
                            if let Err(e) = sc.simulation(&mut |_, _| {}) {
                                return named(e.to_string(), "fuzz.toml");
                            }
                        }
                        Outcome::Accepted
                    }
                    Err(e) => {
                        let m = e.to_string();
                        if m.contains("/nonexistent") {
                            Outcome::Rejected(m)
                        } else {
                            named(m, "fuzz.toml")
                        }
                    }
                }
            }
            Target::ToolPath => {
                let src = String::from_utf8_lossy(input);
                match incise_fem::toolpath::ToolPath::parse(&src, Path::new("fuzz.csv")) {
                    Ok(p) => {
                        let d = p.duration();
                        for t in [-1.0, 0.0, d * 0.37, d, d + 1.0] {
                            let q = p.at(t);
                            let g = p.gripper_at(t);
                            if !(q.position.iter().all(|c| c.is_finite())
                                && (0.0..=1.0).contains(&g))
                            {
                                return Outcome::Failed(format!(
                                    "at t = {t}: {:?}, gripper {g}",
                                    q.position
                                ));
                            }
                        }
                        Outcome::Accepted
                    }
                    Err(e) => named(e.to_string(), "fuzz.csv"),
                }
            }
            Target::Mcap => {
                let mut n = 0u64;
                let r = incise_recorder::read::read_bytes(input, Path::new("fuzz.mcap"), |m| {
                    n += 1;
                    // what replay does with each message: decode it as its topic's type
                    let _ = decode_as(m.channel.topic.as_str(), m.data);
                });
                match r {
                    Ok(info) if info.messages == n => Outcome::Accepted,
                    Ok(info) => Outcome::Failed(format!(
                        "{} messages counted, {n} handed over",
                        info.messages
                    )),
                    Err(e) => named(e.to_string(), "fuzz.mcap"),
                }
            }
            Target::Cdr => {
                let Some((&which, body)) = input.split_first() else {
                    return Outcome::Rejected("empty".into());
                };
                cdr_round_trip(which, body)
            }
        }
    }
}

fn named(message: String, name: &str) -> Outcome {
    if message.contains(name) {
        Outcome::Rejected(message)
    } else {
        Outcome::Failed(format!("an error that does not name {name}: {message}"))
    }
}

/// The CDR types a bag or the bridge decodes, by index (the fuzz input's first byte, modulo).
pub const CDR_TYPES: usize = 12;

fn decode_as(topic: &str, data: &[u8]) -> bool {
    use incise_recorder::cdr::decode;
    match topic {
        "/incise/tool/pose" => decode::<shm::ToolPose>(data).is_ok(),
        "/incise/tool/wrench" => decode::<shm::ToolWrench>(data).is_ok(),
        "/incise/sim/contact" => decode::<shm::ContactModel>(data).is_ok(),
        "/incise/sim/stats" => decode::<shm::SimStats>(data).is_ok(),
        "/incise/sim/surface" => decode::<shm::Surface>(data).is_ok(),
        _ => false,
    }
}

/// Decode `body` as CDR type `which`; what decodes must encode and decode again.
fn cdr_round_trip(which: u8, body: &[u8]) -> Outcome {
    fn rt<T: serde::Serialize + serde::de::DeserializeOwned>(body: &[u8]) -> Outcome {
        use incise_recorder::cdr::{decode, encode};
        match decode::<T>(body) {
            Ok(v) => match encode(&v).map(|b| decode::<T>(&b).map(|_| ())) {
                Ok(Ok(())) => Outcome::Accepted,
                Ok(Err(e)) => Outcome::Failed(format!("re-encoded value does not decode: {e}")),
                Err(e) => Outcome::Failed(format!("a decoded value does not encode: {e}")),
            },
            Err(e) => Outcome::Rejected(e.to_string()),
        }
    }
    match which as usize % CDR_TYPES {
        0 => rt::<shm::ToolPose>(body),
        1 => rt::<shm::ToolWrench>(body),
        2 => rt::<shm::ContactModel>(body),
        3 => rt::<shm::SimStats>(body),
        4 => rt::<shm::Surface>(body),
        5 => rt::<ros::PoseStamped>(body),
        6 => rt::<ros::WrenchStamped>(body),
        7 => rt::<ros::OmniFeedback>(body),
        8 => rt::<ros::JointState>(body),
        9 => rt::<ros::Float64MultiArray>(body),
        10 => rt::<ros::TFMessage>(body),
        _ => rt::<ros::MarkerArray>(body),
    }
}

/// Tokens text mutation inserts (TOML structure, the scene's keys, numbers that matter).
const TOKENS: &[&str] = &[
    "[",
    "]",
    "[[",
    "]]",
    "{",
    "}",
    "=",
    ",",
    ".",
    "\"",
    "'",
    "#",
    "\n",
    " ",
    "-",
    "+",
    "e",
    "0",
    "1",
    "-1",
    "1e308",
    "-1e308",
    "1e-308",
    "nan",
    "inf",
    "-inf",
    "4294967296",
    "9e18",
    "18446744073709551616",
    "0.5",
    "[volume]",
    "[grid]",
    "[[material]]",
    "[[fixed]]",
    "[solver]",
    "[tool]",
    "[[tool]]",
    "[[cut]]",
    "[collision]",
    "phantom = \"box\"",
    "size = [8, 8, 8]",
    "voxel_size = ",
    "levels = ",
    "label = ",
    "young_modulus = ",
    "poisson_ratio = ",
    "density = ",
    "box = { min = [0, 0, 0], max = [1, 1, 1] }",
    "gravity = ",
    "dt = ",
    "shape = \"blade\"",
    "shape = \"grasper\"",
    "radius = ",
    "nifti = \"x.nii\"",
    "0, 0, 0, 0",
    "0, 0, 0, 0, 0, 0, 0, 1",
    ", 1",
    "\r\n",
    "\u{feff}",
];

/// One mutant of `base` (`other`: a second corpus entry to splice from).
pub fn mutate(rng: &mut impl Rng, base: &[u8], other: &[u8], text: bool) -> Vec<u8> {
    let mut b = base.to_vec();
    for _ in 0..rng.gen_range(1..6) {
        match rng.gen_range(0..9) {
            0 if !b.is_empty() => {
                let i = rng.gen_range(0..b.len());
                b[i] ^= 1 << rng.gen_range(0..8);
            }
            1 if !b.is_empty() => {
                let i = rng.gen_range(0..b.len());
                b[i] = rng.gen();
            }
            2 => {
                let n = rng.gen_range(0..=b.len());
                b.truncate(n);
            }
            3 if b.len() >= 8 => {
                // an interesting value over a field (little endian, 2, 4 or 8 bytes)
                let i = rng.gen_range(0..b.len() - 7);
                let v: [u8; 8] = match rng.gen_range(0..10) {
                    0 => 0u64.to_le_bytes(),
                    1 => u64::MAX.to_le_bytes(),
                    2 => (i32::MAX as u64).to_le_bytes(),
                    3 => (u32::MAX as u64).to_le_bytes(),
                    4 => f64::NAN.to_le_bytes(),
                    5 => f64::INFINITY.to_le_bytes(),
                    6 => ((f32::NAN.to_bits() as u64) | 0x7fff_0000_0000).to_le_bytes(),
                    7 => (1u64 << 31).to_le_bytes(),
                    8 => 32767u64.to_le_bytes(),
                    _ => (b.len() as u64 * rng.gen_range(2..1000)).to_le_bytes(),
                };
                let w = [2, 4, 8][rng.gen_range(0..3)];
                b[i..i + w].copy_from_slice(&v[..w]);
            }
            4 => {
                let i = rng.gen_range(0..=b.len());
                let extra: Vec<u8> = (0..rng.gen_range(1..16)).map(|_| rng.gen()).collect();
                b.splice(i..i, extra);
            }
            5 if !other.is_empty() => {
                // splice: a piece of another input
                let (a, z) = {
                    let a = rng.gen_range(0..other.len());
                    (a, rng.gen_range(a..=other.len().min(a + 256)))
                };
                let i = rng.gen_range(0..=b.len());
                b.splice(i..i, other[a..z].iter().copied());
            }
            6 if b.len() > 1 => {
                // delete a run
                let i = rng.gen_range(0..b.len());
                let n = rng.gen_range(1..=(b.len() - i).min(64));
                b.drain(i..i + n);
            }
            7 if !b.is_empty() => {
                // duplicate a run (repeated records, repeated keys)
                let i = rng.gen_range(0..b.len());
                let n = rng.gen_range(1..=(b.len() - i).min(512));
                let run: Vec<u8> = b[i..i + n].to_vec();
                b.splice(i..i, run);
            }
            8 if text => {
                let t = TOKENS[rng.gen_range(0..TOKENS.len())].as_bytes();
                let i = rng.gen_range(0..=b.len());
                b.splice(i..i, t.iter().copied());
            }
            _ => {}
        }
    }
    b
}

/// A campaign's result.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Report {
    pub target: String,
    pub seconds: f64,
    pub executions: u64,
    pub accepted: u64,
    pub rejected: u64,
    pub seeds: usize,
    /// Accepted mutants kept to mutate further.
    pub pool: usize,
    /// The most any input allocated at once, and the largest single request, bytes.
    pub peak_bytes: u64,
    pub largest_bytes: u64,
    /// Whether the counting allocator measured (false: the bound was not checked).
    pub allocations_counted: bool,
    /// The first property that failed: what, and the input (hex of its first 256 bytes).
    pub failure: Option<String>,
    pub failing_input: Option<Vec<u8>>,
}

/// Fuzz `target` from `seeds` for `budget` (and at least `min_runs` inputs), deterministically
/// from `seed`; stops at the first failure.
pub fn campaign(
    target: Target,
    seeds: &[Vec<u8>],
    budget: Duration,
    min_runs: u64,
    seed: u64,
) -> Report {
    // the small bounds the campaign checks the readers against
    // SAFETY (edition 2021: set_var is safe): set before any reader runs; the variables are only
    // read by this process's readers
    std::env::set_var("INCISE_MAX_VOXELS", FUZZ_VOXELS.to_string());
    std::env::set_var("INCISE_MAX_VOLUME_BYTES", FUZZ_VOLUME_BYTES.to_string());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut r = Report {
        target: target.name().into(),
        seeds: seeds.len(),
        allocations_counted: alloc::installed(),
        ..Default::default()
    };
    let mut pool: Vec<Vec<u8>> = Vec::new();
    const POOL: usize = 2000;
    let start = Instant::now();
    // every seed as it is first, then mutants
    let mut queue: Vec<Vec<u8>> = seeds.to_vec();
    while start.elapsed() < budget || r.executions < min_runs {
        let input = match queue.pop() {
            Some(s) => s,
            None => {
                let from = |rng: &mut rand_chacha::ChaCha8Rng| -> &Vec<u8> {
                    if !pool.is_empty() && rng.gen_bool(0.5) {
                        &pool[rng.gen_range(0..pool.len())]
                    } else {
                        &seeds[rng.gen_range(0..seeds.len())]
                    }
                };
                let (a, b) = (from(&mut rng).clone(), from(&mut rng).clone());
                mutate(&mut rng, &a, &b, target.text())
            }
        };
        let (out, usage) = alloc::measure(|| std::panic::catch_unwind(|| target.run(&input)));
        r.executions += 1;
        r.peak_bytes = r.peak_bytes.max(usage.peak_bytes);
        r.largest_bytes = r.largest_bytes.max(usage.largest_bytes);
        let failure = match out {
            Err(p) => Some(format!(
                "panicked: {}",
                p.downcast_ref::<String>()
                    .map(String::as_str)
                    .or_else(|| p.downcast_ref::<&str>().copied())
                    .unwrap_or("(no message)")
            )),
            Ok(Outcome::Failed(why)) => Some(why),
            Ok(Outcome::Accepted) => {
                r.accepted += 1;
                if pool.len() < POOL {
                    pool.push(input.clone());
                } else {
                    let i = rng.gen_range(0..POOL);
                    pool[i] = input.clone();
                }
                None
            }
            Ok(Outcome::Rejected(_)) => {
                r.rejected += 1;
                None
            }
        };
        let bound = target.bound(input.len());
        let failure = failure.or_else(|| {
            (usage.peak_bytes > bound).then(|| {
                format!(
                    "allocated {} bytes at once for a {}-byte input: over the bound {bound}",
                    usage.peak_bytes,
                    input.len()
                )
            })
        });
        if let Some(f) = failure {
            r.failure = Some(f);
            r.failing_input = Some(input);
            break;
        }
    }
    r.pool = pool.len();
    r.seconds = start.elapsed().as_secs_f64();
    r
}

/// The seed corpus of `target` in `dir` (`fuzz/corpus`): every file of `dir/<target>/`.
pub fn load_corpus(dir: &Path, target: Target) -> std::io::Result<Vec<Vec<u8>>> {
    let mut files: Vec<_> = std::fs::read_dir(dir.join(target.name()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    files.iter().map(std::fs::read).collect()
}
