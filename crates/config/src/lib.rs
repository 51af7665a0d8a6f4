//! Loading TOML configs. Every stage's config is a serde struct with `deny_unknown_fields`;
//! this crate turns a file into one and, when that fails, says which file, which key and why
//! (unknown key, wrong type, invalid value), with the line and column.
//!
//! [`seed`] holds the seed mixing every stage derives its random streams with.
//!
//! Depends on nothing else of stalefusion; every crate that reads a config may use it.

pub mod seed;

use serde::de::DeserializeOwned;
use std::path::{Path, PathBuf};

/// A config that could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The file is not valid TOML or does not match the config's shape.
    #[error("invalid config {path}: {location}key `{key}`: {message}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// Dotted path of the offending key (`rig.cameras[2].width`), or `<root>`.
        key: String,
        /// `line L, column C: ` where known.
        location: String,
        /// What is wrong.
        message: String,
    },
    /// The values parse but are inconsistent (checked after parsing).
    #[error("invalid config {path}: {message}")]
    Value {
        /// The file.
        path: PathBuf,
        /// What is wrong, naming the key.
        message: String,
    },
}

/// Parses TOML text as a `T`, naming `path` in errors.
pub fn from_str<T: DeserializeOwned>(text: &str, path: &Path) -> Result<T, ConfigError> {
    let de = toml::Deserializer::parse(text).map_err(|e| invalid(path, text, String::new(), &e))?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let key = e.path().to_string();
        invalid(path, text, key, e.inner())
    })
}

/// Reads and parses a TOML file as a `T`.
pub fn load<T: DeserializeOwned>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    from_str(&text, path)
}

/// A value error for a config file (for checks done after parsing).
pub fn value_error(path: &Path, message: impl Into<String>) -> ConfigError {
    ConfigError::Value {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn invalid(path: &Path, text: &str, key: String, e: &toml::de::Error) -> ConfigError {
    let location = e
        .span()
        .map(|span| {
            let before = &text[..span.start.min(text.len())];
            let line = before.matches('\n').count() + 1;
            let column = before.len() - before.rfind('\n').map_or(0, |i| i + 1) + 1;
            format!("line {line}, column {column}: ")
        })
        .unwrap_or_default();
    // serde_path_to_error reports "." for the root; an unknown key inside a table is named in
    // the message, so append it to the path for a complete key (unless the path already ends
    // with it, as it does for some tables).
    let message = e.message().trim().to_string();
    let mut key = if key.is_empty() || key == "." {
        String::new()
    } else {
        key
    };
    if let Some(unknown) = message
        .strip_prefix("unknown field `")
        .and_then(|rest| rest.split('`').next())
    {
        key = if key.is_empty() {
            unknown.to_string()
        } else if key == unknown || key.ends_with(&format!(".{unknown}")) {
            key
        } else {
            format!("{key}.{unknown}")
        };
    }
    if key.is_empty() {
        key = "<root>".to_string();
    }
    ConfigError::Invalid {
        path: path.to_path_buf(),
        key,
        location,
        message,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Camera {
        name: String,
        #[serde(default)]
        width: u32,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Rig {
        seed: u64,
        #[serde(default)]
        cameras: Vec<Camera>,
    }

    fn err(text: &str) -> String {
        from_str::<Rig>(text, Path::new("configs/sim/x.toml"))
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn parses_valid_config() {
        let rig: Rig = from_str(
            "seed = 3\n[[cameras]]\nname = \"front\"\nwidth = 10\n",
            Path::new("a.toml"),
        )
        .unwrap();
        assert_eq!(
            rig.cameras[0],
            Camera {
                name: "front".into(),
                width: 10
            }
        );
    }

    #[test]
    fn unknown_key_names_key_and_file() {
        let e = err("seed = 3\n[[cameras]]\nname = \"front\"\nwidht = 10\n");
        assert!(e.contains("configs/sim/x.toml"), "{e}");
        assert!(e.contains("key `cameras[0].widht`:"), "{e}");
        assert!(e.contains("line 4"), "{e}");
    }

    /// A nested table names the unknown key once (`train.bogus`, not `train.bogus.bogus`).
    #[test]
    fn unknown_key_in_a_nested_table_is_named_once() {
        #[derive(Debug, Deserialize)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct Train {
            #[serde(default)]
            steps: u64,
        }
        #[derive(Debug, Deserialize)]
        #[serde(deny_unknown_fields)]
        #[allow(dead_code)]
        struct Run {
            train: Train,
        }
        for text in ["[train]\nsteps = 3\nbogus = 4\n", "train.bogus = 4\n"] {
            let e = from_str::<Run>(text, Path::new("run.toml"))
                .unwrap_err()
                .to_string();
            assert!(e.contains("key `train.bogus`:"), "{text:?}: {e}");
        }
    }

    #[test]
    fn wrong_type_names_key_and_file() {
        let e = err("seed = \"three\"\n");
        assert!(
            e.contains("configs/sim/x.toml") && e.contains("key `seed`"),
            "{e}"
        );
        let e = err("seed = 1\n[[cameras]]\nname = \"f\"\nwidth = -3\n");
        assert!(e.contains("cameras[0].width"), "{e}");
    }

    #[test]
    fn syntax_error_gives_line() {
        let e = err("seed = = 3\n");
        assert!(
            e.contains("configs/sim/x.toml") && e.contains("line 1"),
            "{e}"
        );
    }

    #[test]
    fn missing_file_names_it() {
        let e = load::<Rig>(Path::new("/nonexistent/rig.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("/nonexistent/rig.toml"), "{e}");
    }
}
