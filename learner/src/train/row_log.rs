//! The CSV files of a run directory (`metrics.csv`, `validation.csv`): one
//! row per iteration, the iteration in the first column, written so that a
//! kill at any moment leaves a run that resumes.
//!
//! - Each row goes out in one `write_all` of the whole line.
//! - On resume, the rows past the checkpoint and a torn last line are
//!   dropped by writing the kept rows to a temporary file and renaming it
//!   over the old one: a kill during the rewrite leaves the old file whole.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;

use super::checkpoint::write_into_place;

/// A run's CSV file, open for appending rows.
pub struct RowLog {
    file: File,
    path: PathBuf,
}

impl RowLog {
    /// Opens `path` for a run that continues after iteration `start` (0 for
    /// a new run): keeps the header and the complete rows of iterations up
    /// to `start`, and returns those rows. A file with another header is
    /// refused.
    pub fn open(path: &Path, header: &str, start: usize) -> anyhow::Result<(Self, Vec<String>)> {
        let old = match std::fs::read_to_string(path) {
            Ok(text) => Some(text),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
        };
        let (kept, unchanged) = match &old {
            Some(text) => kept_rows(text, header, start).with_context(|| format!("{}", path.display()))?,
            None => (Vec::new(), false),
        };
        if !unchanged {
            let mut text =
                String::with_capacity(header.len() + 1 + kept.iter().map(|r| r.len() + 1).sum::<usize>());
            for line in std::iter::once(header).chain(kept.iter().map(String::as_str)) {
                text.push_str(line);
                text.push('\n');
            }
            write_into_place(path, text)?;
        }
        let file = OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("cannot append to {}", path.display()))?;
        let log = Self {
            file,
            path: path.to_path_buf(),
        };
        Ok((log, kept))
    }

    /// Appends one row (without its newline) in a single write.
    pub fn append(&mut self, row: &str) -> anyhow::Result<()> {
        let mut line = String::with_capacity(row.len() + 1);
        line.push_str(row);
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .with_context(|| format!("cannot append to {}", self.path.display()))
    }
}

/// The rows of `text` to keep for a run continuing after iteration `start`,
/// and whether they are the whole file as it stands (nothing to rewrite).
fn kept_rows(text: &str, header: &str, start: usize) -> anyhow::Result<(Vec<String>, bool)> {
    // A last line without its newline is torn: a kill cut its write short.
    let complete = match text.rfind('\n') {
        Some(end) => &text[..end + 1],
        None => "",
    };
    let torn = complete.len() < text.len();
    let mut lines = complete.lines();
    match lines.next() {
        Some(h) if h == header => {}
        Some(h) => anyhow::bail!("has the header `{h}`, not this build's `{header}`"),
        None => return Ok((Vec::new(), false)),
    }
    let mut kept = Vec::new();
    let mut dropped = torn;
    for line in lines {
        let iteration: Option<usize> = line.split(',').next().and_then(|i| i.parse().ok());
        match iteration {
            Some(i) if i <= start => kept.push(line.to_string()),
            _ => dropped = true,
        }
    }
    Ok((kept, !dropped))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::checkpoint::staging;

    /// A rows file in a folder of its own, removed with the returned guard.
    fn scratch(name: &str) -> (tempfile::TempDir, PathBuf) {
        let dir = tempfile::Builder::new()
            .prefix(&format!("row-log-{name}-"))
            .tempdir()
            .unwrap();
        let path = dir.path().join("rows.csv");
        (dir, path)
    }

    #[test]
    fn a_resume_keeps_the_rows_up_to_its_start_and_drops_a_torn_line() {
        let (_dir, path) = scratch("torn");
        std::fs::write(&path, "iteration,x\n1,a\n2,b\n3,c\n4,d").unwrap();
        let (mut log, kept) = RowLog::open(&path, "iteration,x", 2).unwrap();
        assert_eq!(kept, ["1,a", "2,b"]);
        log.append("3,e").unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "iteration,x\n1,a\n2,b\n3,e\n"
        );
        assert!(!staging(&path).exists());
    }

    #[test]
    fn a_torn_line_within_the_checkpoint_is_dropped_too() {
        let (_dir, path) = scratch("torn-early");
        std::fs::write(&path, "iteration,x\n1,a\n2,").unwrap();
        let (_, kept) = RowLog::open(&path, "iteration,x", 5).unwrap();
        assert_eq!(kept, ["1,a"]);
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "iteration,x\n1,a\n");
    }

    #[test]
    fn a_new_file_gets_its_header_and_another_header_is_refused() {
        let (_dir, path) = scratch("header");
        let (mut log, kept) = RowLog::open(&path, "iteration,x", 0).unwrap();
        assert!(kept.is_empty());
        log.append("1,a").unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "iteration,x\n1,a\n");
        let err = RowLog::open(&path, "iteration,y", 1).err().unwrap();
        assert!(format!("{err:#}").contains("iteration,x"), "{err:#}");
    }

    #[test]
    fn an_intact_file_is_appended_to_without_a_rewrite() {
        let (_dir, path) = scratch("intact");
        std::fs::write(&path, "iteration,x\n1,a\n").unwrap();
        let before = std::fs::metadata(&path).unwrap();
        let (_, kept) = RowLog::open(&path, "iteration,x", 1).unwrap();
        assert_eq!(kept, ["1,a"]);
        use std::os::unix::fs::MetadataExt;
        assert_eq!(
            std::fs::metadata(&path).unwrap().ino(),
            before.ino(),
            "renamed over"
        );
    }
}
