//! The read-once benchmarking switch behind [`crate::conv::conv_path`] and
//! [`crate::norm_act::norm_act_path`]: an environment variable naming one of a few paths, read on
//! first use, that a setter can override.

use std::sync::atomic::{AtomicU8, Ordering};

/// One switch: `names[i]` selects path `i`; path 0 is the default.
pub(crate) struct PathSwitch {
    var: &'static str,
    names: &'static [&'static str],
    /// 0: not read yet; otherwise the path's index + 1.
    state: AtomicU8,
}

impl PathSwitch {
    pub(crate) const fn new(var: &'static str, names: &'static [&'static str]) -> Self {
        Self {
            var,
            names,
            state: AtomicU8::new(0),
        }
    }

    /// The path in use: the last [`Self::set`], else the environment variable, else 0.
    pub(crate) fn get(&self) -> usize {
        match self.state.load(Ordering::Relaxed) {
            0 => {
                let path = self.read_env();
                // A concurrent `set` wins over the environment.
                let _ = self.state.compare_exchange(
                    0,
                    path as u8 + 1,
                    Ordering::Relaxed,
                    Ordering::Relaxed,
                );
                self.get()
            }
            n => n as usize - 1,
        }
    }

    /// Forces path `path` for the whole process.
    pub(crate) fn set(&self, path: usize) {
        self.state.store(path as u8 + 1, Ordering::Relaxed);
    }

    fn read_env(&self) -> usize {
        std::env::var(self.var).map_or(0, |v| self.parse(&v))
    }

    /// The path `value` names (case and surrounding space ignored; empty is the default).
    pub(crate) fn parse(&self, value: &str) -> usize {
        let value = value.trim().to_ascii_lowercase();
        if value.is_empty() {
            return 0;
        }
        self.names
            .iter()
            .position(|n| *n == value)
            .unwrap_or_else(|| {
                // A benchmarking switch: say so rather than fail a run over a typo.
                eprintln!(
                    "{}={value:?} is not one of {}; using {}",
                    self.var,
                    self.names.join(", "),
                    self.names[0]
                );
                0
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_select_paths_and_a_setter_wins() {
        let s = PathSwitch::new(
            "STALEFUSION_TEST_SWITCH_NEVER_SET",
            &["fused", "composed", "skip"],
        );
        assert_eq!(s.parse(" Composed "), 1);
        assert_eq!(s.parse("skip"), 2);
        assert_eq!(s.parse(""), 0);
        assert_eq!(s.parse("typo"), 0);
        assert_eq!(s.get(), 0, "unset variable: the default");
        s.set(2);
        assert_eq!(s.get(), 2);
        s.set(1);
        assert_eq!(s.get(), 1);
    }
}
