//! A terminal progress bar: steps, loss, samples/s and ETA. Hidden when stderr is not a
//! terminal or the `CI` environment variable is set.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;

/// Whether a progress bar should be drawn: stderr is a terminal and `CI` is unset.
pub fn should_show() -> bool {
    std::io::stderr().is_terminal() && std::env::var_os("CI").is_none()
}

/// The training progress bar (a no-op when hidden).
pub struct Progress {
    bar: ProgressBar,
}

impl Progress {
    /// A bar over `total` steps starting at `start`; drawn only when `show`.
    pub fn new(start: u64, total: u64, show: bool) -> Self {
        let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden());
        if show {
            bar.set_draw_target(ProgressDrawTarget::stderr());
        }
        let style = ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} {msg} ETA {eta_precise}",
        )
        .expect("valid template")
        .progress_chars("=> ");
        bar.set_style(style);
        bar.set_position(start);
        bar.reset_eta();
        Self { bar }
    }

    /// Advances to `step` completed steps, showing the loss and throughput.
    pub fn update(&self, step: u64, loss: f64, samples_per_s: f64) {
        self.bar.set_position(step);
        self.bar
            .set_message(format!("loss {loss:.4} · {samples_per_s:.1} samples/s"));
    }

    /// Prints a line above the bar (nothing when the bar is hidden).
    pub fn println(&self, message: impl AsRef<str>) {
        self.bar.println(message);
    }

    /// Leaves the bar where it is.
    pub fn finish(&self) {
        self.bar.abandon();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hidden_bar_is_a_no_op() {
        let p = Progress::new(2, 10, false);
        p.update(3, 0.5, 12.0);
        p.println("hello");
        p.finish();
        assert!(p.bar.is_hidden());
    }
}
