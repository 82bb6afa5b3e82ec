//! Output files named on a command line, checked before the work starts: a
//! robot must not move, nor a load run for minutes, only to find at the end
//! that its recording or report cannot be written.

use std::path::{Path, PathBuf};

/// An output path that cannot be written.
#[derive(Debug, thiserror::Error)]
#[error("{flag} {}: cannot be written: {error}", path.display())]
pub struct UnwritablePath {
    /// The flag that named it, e.g. `--record`.
    pub flag: &'static str,
    /// The path as given.
    pub path: PathBuf,
    /// Why (no such directory, permission denied, is a directory, ...);
    /// part of the message, so not a separate source.
    pub error: std::io::Error,
}

/// Checks that `path` can be opened for writing, as `flag` will need it:
/// opens it without truncating, and removes it again if it did not exist.
/// What is there stays as it is.
pub fn check_writable(flag: &'static str, path: &Path) -> Result<(), UnwritablePath> {
    let existed = path.symlink_metadata().is_ok();
    std::fs::OpenOptions::new().write(true).create(true).truncate(false).open(path).map_err(|error| UnwritablePath {
        flag,
        path: path.to_owned(),
        error,
    })?;
    if !existed {
        let _ = std::fs::remove_file(path);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_directories_and_directories_are_refused_naming_the_flag() {
        let dir = std::env::temp_dir().join(format!("tacsushi-paths-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let err = check_writable("--plot", &dir.join("absent/x.svg")).unwrap_err().to_string();
        assert!(err.starts_with(&format!("--plot {}/absent/x.svg: cannot be written: ", dir.display())), "{err}");
        assert!(check_writable("--csv", &dir).unwrap_err().to_string().starts_with("--csv "));
        // A new file is not left behind; an existing one keeps its content.
        let fresh = dir.join("fresh.csv");
        check_writable("--csv", &fresh).unwrap();
        assert!(!fresh.exists());
        std::fs::write(&fresh, "keep").unwrap();
        check_writable("--csv", &fresh).unwrap();
        assert_eq!(std::fs::read_to_string(&fresh).unwrap(), "keep");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
