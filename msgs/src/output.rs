//! Every file an incise command writes is written whole or not at all: to a hidden temporary
//! file beside the target (same file system), synced, then renamed over it — a crash, a full
//! disk or an error mid-way leaves the old file (or none), never half of the new one. An output
//! that is one of the command's inputs (the same file under another name, or a link to it) is
//! refused: writing it would destroy what is being read.

use std::io::Write;
use std::path::{Path, PathBuf};

/// Whether two paths name one file (same device and inode; a path that does not exist is no
/// file).
pub fn same_file(a: &Path, b: &Path) -> bool {
    use std::os::unix::fs::MetadataExt;
    match (std::fs::metadata(a), std::fs::metadata(b)) {
        (Ok(x), Ok(y)) => x.dev() == y.dev() && x.ino() == y.ino(),
        _ => false,
    }
}

/// The temporary file an output is written to before it is renamed over the output: beside it,
/// hidden, named for this process, ending as the output does (writers that choose a format by
/// extension still see it).
pub fn part_path(output: &Path) -> PathBuf {
    let name = output
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    output.with_file_name(format!(".part-{}-{name}", std::process::id()))
}

/// An output that is one of `inputs` is an error saying so.
pub fn refuse_input(output: &Path, inputs: &[&Path]) -> std::io::Result<()> {
    match inputs.iter().find(|i| same_file(i, output)) {
        Some(i) => Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "is the input {} itself: write the output to another file",
                i.display()
            ),
        )),
        None => Ok(()),
    }
}

/// Write `output` whole through a writer that needs a path (`write` gets the temporary file's
/// path, and must have closed and synced it when it returns): renamed over `output` on success,
/// removed on failure. `inputs` as in [`write_whole`]; `io` makes the caller's error of this
/// function's own (refusal, rename).
pub fn write_via<T, E>(
    output: &Path,
    inputs: &[&Path],
    io: impl Fn(std::io::Error) -> E,
    write: impl FnOnce(&Path) -> Result<T, E>,
) -> Result<T, E> {
    refuse_input(output, inputs).map_err(&io)?;
    let tmp = part_path(output);
    let written = write(&tmp).and_then(|t| std::fs::rename(&tmp, output).map(|_| t).map_err(&io));
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

/// Write `output` whole with `write` (given a buffered writer on the temporary file), refusing
/// an output that is one of `inputs`. Special files (`/dev/null`, a pipe) are written directly:
/// there is nothing to replace and they cannot be renamed over.
pub fn write_whole(
    output: &Path,
    inputs: &[&Path],
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> std::io::Result<()> {
    refuse_input(output, inputs)?;
    if std::fs::metadata(output).is_ok_and(|m| !m.is_file() && !m.is_dir()) {
        let mut f = std::io::BufWriter::new(std::fs::OpenOptions::new().write(true).open(output)?);
        write(&mut f)?;
        return f.flush();
    }
    write_via(
        output,
        &[],
        |e| e,
        |tmp| {
            let mut f = std::io::BufWriter::new(std::fs::File::create(tmp)?);
            write(&mut f)?;
            let file = f.into_inner().map_err(|e| e.into_error())?;
            file.sync_all()
        },
    )
}

/// [`write_whole`] of bytes.
pub fn write_bytes(output: &Path, inputs: &[&Path], bytes: &[u8]) -> std::io::Result<()> {
    write_whole(output, inputs, |w| w.write_all(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_leaves_the_old_file_and_an_input_is_refused() {
        let dir = std::env::temp_dir().join(format!("incise-output-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let out = dir.join("out.txt");
        write_bytes(&out, &[], b"old").unwrap();
        let e = write_whole(&out, &[], |w| {
            w.write_all(b"half of the new")?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert_eq!(e.to_string(), "disk full");
        assert_eq!(std::fs::read(&out).unwrap(), b"old", "the old file stays");
        assert!(!part_path(&out).exists(), "no temporary file left");
        // the input itself, and a link to it
        let link = dir.join("link.txt");
        std::os::unix::fs::symlink(&out, &link).unwrap();
        for o in [&out, &link] {
            let e = write_bytes(o, &[&out], b"new").unwrap_err();
            assert!(e.to_string().contains("is the input"), "{e}");
        }
        assert_eq!(std::fs::read(&out).unwrap(), b"old");
        write_bytes(&out, &[], b"new").unwrap();
        assert_eq!(std::fs::read(&out).unwrap(), b"new");
        // a special file is written directly
        write_bytes(Path::new("/dev/null"), &[], b"x").unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
