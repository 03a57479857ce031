//! Progress bars of the long stages (SFT, evaluation) and SFT's reported final loss.

use indicatif::{ProgressBar, ProgressStyle};

/// SFT's progress bar and its last 20 losses, whose mean is the reported final loss.
pub struct LossTracker {
    bar: ProgressBar,
    recent: std::collections::VecDeque<f64>,
}

impl LossTracker {
    pub fn new(steps: usize) -> Self {
        Self { bar: progress(steps as u64, "SFT"), recent: Default::default() }
    }

    /// Continues a run that stopped after `done` of `steps` steps with these last losses.
    pub fn resumed(steps: usize, done: usize, recent: Vec<f64>) -> Self {
        let tracker = Self { bar: progress(steps as u64, "SFT"), recent: recent.into() };
        tracker.bar.set_position(done as u64);
        tracker
    }

    /// The last (at most 20) losses, oldest first.
    pub fn recent(&self) -> Vec<f64> {
        self.recent.iter().copied().collect()
    }

    pub fn step(&mut self, loss: f64) {
        self.recent.push_back(loss);
        if self.recent.len() > 20 {
            self.recent.pop_front();
        }
        self.bar.set_message(format!("loss {loss:.3}"));
        self.bar.inc(1);
    }

    pub fn finish(self) -> f64 {
        self.bar.finish();
        self.recent.iter().sum::<f64>() / self.recent.len().max(1) as f64
    }
}

pub fn progress(total: u64, stage: &str) -> ProgressBar {
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{stage:>6} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}}<{{eta_precise}}] {{msg}}"
        ))
        .expect("valid template"),
    );
    bar
}
