//! Progress on stderr: live bars on a terminal, plain time-stamped lines anywhere else (a log
//! file, CI, `nohup`, a cluster job), nothing with `--quiet`.
//!
//! Off a terminal every line starts with the UTC time of day, `[12:03:04Z]`, and names what
//! it is about first, so a log can be followed with `tail -f` and searched with `grep`:
//!
//! ```text
//! [12:03:04Z] sp: pool started
//! [12:03:07Z] sp: pool done in 3.1 s
//! [12:03:22Z] sp-lilad step 500/4000 G loss 0.0412 data 0.0398 | val 0.0437 viol 31.0% | 32.4 steps/s, eta 1m48s
//! ```
//!
//! Warnings (`warning: ...`) print in every mode, `--quiet` included; so do errors and the
//! results a command writes to stdout.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use lilad_experiments::{Counter, Observer, Stages as ObservedStages};

/// The options of every command that reports progress.
#[derive(clap::Args, Clone, Debug)]
pub struct ReportArgs {
    /// No progress bars and no progress lines; warnings, errors and results still print.
    #[arg(long)]
    pub quiet: bool,
    /// When stderr is not a terminal: a training line every N steps (besides one at every
    /// validation and one at the end).
    #[arg(long, value_name = "N", default_value_t = 500,
          value_parser = clap::value_parser!(u64).range(1..))]
    pub log_every: u64,
    /// When stderr is not a terminal: a progress line at least every T seconds while a
    /// training run or a pool generation goes on.
    #[arg(long, value_name = "T", default_value_t = 30.0, value_parser = positive_seconds)]
    pub log_secs: f64,
}

impl Default for ReportArgs {
    /// Progress shown, a training line every 500 steps or 30 seconds: the flags' defaults.
    fn default() -> Self {
        Self {
            quiet: false,
            log_every: 500,
            log_secs: 30.0,
        }
    }
}

/// Parses `--log-secs`: a positive, finite number of seconds.
fn positive_seconds(text: &str) -> Result<f64, String> {
    match text.trim().parse::<f64>() {
        Ok(secs) if secs.is_finite() && secs > 0.0 => Ok(secs),
        _ => Err(format!("`{text}` is not a positive number of seconds")),
    }
}

/// How progress is shown.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    /// Live bars (stderr is a terminal).
    Bars,
    /// Plain lines (stderr is a file or a pipe).
    Lines,
    /// Nothing (`--quiet`).
    Quiet,
}

/// Where a command's progress goes: bars, lines or nothing, chosen once from `--quiet` and
/// whether stderr is a terminal.
pub struct Reporter {
    mode: Mode,
    bars: MultiProgress,
    every_steps: u64,
    every: Duration,
}

impl Reporter {
    /// Bars when stderr is a terminal, lines otherwise, nothing with `--quiet`.
    pub fn new(args: &ReportArgs) -> Self {
        let mode = if args.quiet {
            Mode::Quiet
        } else if std::io::stderr().is_terminal() {
            Mode::Bars
        } else {
            Mode::Lines
        };
        let bars = match mode {
            Mode::Bars => MultiProgress::new(),
            Mode::Lines | Mode::Quiet => {
                MultiProgress::with_draw_target(ProgressDrawTarget::hidden())
            }
        };
        Self {
            mode,
            bars,
            every_steps: args.log_every,
            every: Duration::from_secs_f64(args.log_secs),
        }
    }

    /// A line for a log only: printed off a terminal, where no bar shows the same thing.
    pub fn line(&self, text: impl AsRef<str>) {
        if self.mode == Mode::Lines {
            eprintln!("[{}] {}", clock(SystemTime::now()), text.as_ref());
        }
    }

    /// A note for the user in either display (the files a stage wrote), silenced by `--quiet`.
    pub fn note(&self, text: impl AsRef<str>) {
        match self.mode {
            Mode::Bars => {
                let _ = self.bars.println(text.as_ref());
            }
            Mode::Lines => self.line(text),
            Mode::Quiet => {}
        }
    }

    /// A warning, printed in every mode (above the bars on a terminal).
    pub fn warn(&self, text: impl AsRef<str>) {
        self.bars
            .suspend(|| eprintln!("warning: {}", text.as_ref()));
    }

    /// `<subject>: <stage> started`, off a terminal.
    pub fn stage_started(&self, subject: &str, stage: &str) {
        self.line(format!("{subject}: {stage} started"));
    }

    /// `<subject>: <stage> done in <seconds> s`, off a terminal.
    pub fn stage_done(&self, subject: &str, stage: &str, seconds: f64) {
        self.line(format!("{subject}: {stage} done in {seconds:.1} s"));
    }

    /// The progress of a training run of `steps` steps, labelled `label` (`sp-lilad`): a bar
    /// with the message of each step, or a line every `--log-every` steps or `--log-secs`
    /// seconds, at every milestone (a validation) and at the end.
    pub fn training(&self, label: &str, steps: u64) -> Progress<'_> {
        let bar = self.bar(
            steps,
            style("{prefix:>12} [{bar:30}] {pos}/{len} {msg} ({per_sec}, eta {eta})")
                .progress_chars("=> "),
            label,
        );
        Progress::new(self, bar, label, "step", steps, self.every_steps)
    }

    /// The progress of generating a pool of `tasks` tasks of `system`: a bar, or a line every
    /// `--log-secs` seconds (the stage's own lines say when it started and ended).
    pub fn pool(&self, system: &str, tasks: u64) -> Progress<'_> {
        let bar = self.bar(
            tasks,
            style("{prefix:>12} pool {pos}/{len} tasks {wide_bar} {elapsed}"),
            system,
        );
        let mut progress = Progress::new(
            self,
            bar,
            &format!("{system} pool"),
            "task",
            tasks,
            u64::MAX,
        );
        progress.final_line = false;
        progress
    }

    /// The overall progress of a sequence of stages (`table 1`, `count` units of work).
    pub fn stages(&self, label: &str, count: u64, unit: &str) -> Stages<'_> {
        let template =
            format!("{{prefix:>12}} [{{bar:30}}] {{pos}}/{{len}} {unit}, {{msg}} ({{elapsed}})");
        Stages {
            reporter: self,
            bar: self.bar(count, style(&template).progress_chars("=> "), label),
            label: label.to_string(),
            unit: unit.to_string(),
            count,
            done: AtomicU64::new(0),
            started: Instant::now(),
        }
    }

    /// A bar in bars mode (`None` otherwise), added below the others.
    fn bar(&self, len: u64, style: ProgressStyle, prefix: &str) -> Option<ProgressBar> {
        (self.mode == Mode::Bars).then(|| {
            let bar = self.bars.add(ProgressBar::new(len).with_style(style));
            bar.set_prefix(prefix.to_string());
            bar
        })
    }
}

/// A bar style from one of this module's templates.
fn style(template: &str) -> ProgressStyle {
    ProgressStyle::with_template(template).expect("valid template")
}

/// The progress of one counted piece of work: training steps, pool tasks.
pub struct Progress<'r> {
    reporter: &'r Reporter,
    bar: Option<ProgressBar>,
    label: String,
    unit: &'static str,
    total: u64,
    cadence: Cadence,
    /// Where this call started (a resumed run starts past 0): rates count from here.
    first: u64,
    started: Instant,
    /// Whether the last position always gets a line (a pool's end is the stage's own line).
    final_line: bool,
}

impl<'r> Progress<'r> {
    fn new(
        reporter: &'r Reporter,
        bar: Option<ProgressBar>,
        label: &str,
        unit: &'static str,
        total: u64,
        every_units: u64,
    ) -> Self {
        let now = Instant::now();
        Self {
            reporter,
            bar,
            label: label.to_string(),
            unit,
            total,
            cadence: Cadence::new(every_units, reporter.every, 0, now),
            first: 0,
            started: now,
            final_line: true,
        }
    }

    /// The work starts at `first` (past 0 when a run resumes); says so off a terminal.
    pub fn start(&mut self, first: u64) {
        let now = Instant::now();
        self.first = first;
        self.started = now;
        self.cadence = Cadence::new(self.cadence.every_units, self.cadence.every, first, now);
        if let Some(bar) = &self.bar {
            bar.set_position(first);
            bar.reset_eta();
        }
        let (label, unit, total) = (&self.label, self.unit, self.total);
        if first == 0 {
            self.reporter
                .line(format!("{label}: {total} {unit}s started"));
        } else {
            self.reporter
                .line(format!("{label}: resumed at {unit} {first}/{total}"));
        }
    }

    /// `position` units are done; `message` says how they went. A `milestone` (a validation)
    /// always gets a line off a terminal; other positions get one when the cadence is due.
    pub fn update(&mut self, position: u64, message: String, milestone: bool) {
        if let Some(bar) = &self.bar {
            bar.set_position(position);
            bar.set_message(message);
            return;
        }
        if self.reporter.mode != Mode::Lines {
            return;
        }
        let now = Instant::now();
        let last = position >= self.total && self.final_line;
        if milestone || last || self.cadence.due(position, now) {
            self.print(position, &message, now);
            self.cadence.printed(position, now);
        }
    }

    /// The work ended early, at `position` (a V fit that met its target): the total becomes
    /// `position` and the end gets its line off a terminal.
    pub fn end_at(&mut self, position: u64, message: String) {
        self.total = position;
        if let Some(bar) = &self.bar {
            bar.set_length(position);
            bar.set_position(position);
            bar.set_message(message);
            return;
        }
        if self.reporter.mode == Mode::Lines {
            self.print(position, &message, Instant::now());
        }
    }

    /// The work ended: the bar is cleared (as it is when the work fails and the progress is
    /// dropped).
    pub fn finish(self) {}

    /// `[time] <label> <unit> <position>/<total> <message> | <rate> <unit>s/s, eta <eta>`.
    fn print(&self, position: u64, message: &str, now: Instant) {
        let elapsed = now.duration_since(self.started).as_secs_f64();
        let per_second = position.saturating_sub(self.first) as f64 / elapsed.max(1e-9);
        let pace = if position >= self.total {
            format!("done in {}", short_duration(elapsed))
        } else if per_second > 0.0 {
            let remaining = (self.total - position) as f64 / per_second;
            format!("eta {}", short_duration(remaining))
        } else {
            "eta unknown".to_string()
        };
        let message = if message.is_empty() {
            String::new()
        } else {
            format!(" {message}")
        };
        self.reporter.line(format!(
            "{} {} {position}/{}{message} | {} {}s/s, {pace}",
            self.label,
            self.unit,
            self.total,
            rate(per_second),
            self.unit,
        ));
    }
}

impl Drop for Progress<'_> {
    fn drop(&mut self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// The overall progress of a sequence of stages: one bar whose message names the stage under
/// way, or a line per stage started and done and per unit of work finished.
pub struct Stages<'r> {
    reporter: &'r Reporter,
    bar: Option<ProgressBar>,
    label: String,
    unit: String,
    count: u64,
    done: AtomicU64,
    started: Instant,
}

impl Stages<'_> {
    /// `stage` of `subject` (a system) starts.
    pub fn start(&self, subject: &str, stage: &str) {
        if let Some(bar) = &self.bar {
            bar.set_message(format!("{subject}: {stage}"));
        }
        self.reporter.stage_started(subject, stage);
    }

    /// `stage` of `subject` ended after `seconds`.
    pub fn done(&self, subject: &str, stage: &str, seconds: f64) {
        self.reporter.stage_done(subject, stage, seconds);
    }

    /// `n` more units of work are finished.
    pub fn inc(&self, n: u64) {
        if let Some(bar) = &self.bar {
            bar.inc(n);
        }
        let done = self.done.fetch_add(n, Ordering::Relaxed) + n;
        self.reporter.line(format!(
            "{}: {}/{} {} ({} so far)",
            self.label,
            done,
            self.count,
            self.unit,
            short_duration(self.started.elapsed().as_secs_f64())
        ));
    }

    /// All stages ended: the bar is cleared.
    pub fn finish_and_clear(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}

/// The libraries' pipelines report here: each event goes to the display chosen.
impl Observer for Reporter {
    fn line(&self, text: &str) {
        Reporter::line(self, text);
    }

    fn note(&self, text: &str) {
        Reporter::note(self, text);
    }

    fn warn(&self, text: &str) {
        Reporter::warn(self, text);
    }

    fn stage_started(&self, subject: &str, stage: &str) {
        Reporter::stage_started(self, subject, stage);
    }

    fn stage_done(&self, subject: &str, stage: &str, seconds: f64) {
        Reporter::stage_done(self, subject, stage, seconds);
    }

    fn training(&self, label: &str, steps: u64) -> Box<dyn Counter + '_> {
        Box::new(Reporter::training(self, label, steps))
    }

    fn pool(&self, system: &str, tasks: u64) -> Box<dyn Counter + '_> {
        Box::new(Reporter::pool(self, system, tasks))
    }

    fn stages(&self, label: &str, count: u64, unit: &str) -> Box<dyn ObservedStages + '_> {
        Box::new(Reporter::stages(self, label, count, unit))
    }
}

impl Counter for Progress<'_> {
    fn start(&mut self, first: u64) {
        Progress::start(self, first);
    }

    fn update(&mut self, position: u64, message: String, milestone: bool) {
        Progress::update(self, position, message, milestone);
    }

    fn end_at(&mut self, position: u64, message: String) {
        Progress::end_at(self, position, message);
    }
}

impl ObservedStages for Stages<'_> {
    fn start(&self, subject: &str, stage: &str) {
        Stages::start(self, subject, stage);
    }

    fn done(&self, subject: &str, stage: &str, seconds: f64) {
        Stages::done(self, subject, stage, seconds);
    }

    fn inc(&self, n: u64) {
        Stages::inc(self, n);
    }

    fn finish(&self) {
        self.finish_and_clear();
    }
}

/// When the next progress line is due: `every_units` units or `every` time after the last
/// one, whichever comes first.
#[derive(Clone, Copy, Debug)]
struct Cadence {
    every_units: u64,
    every: Duration,
    last_position: u64,
    last_at: Instant,
}

impl Cadence {
    fn new(every_units: u64, every: Duration, position: u64, now: Instant) -> Self {
        Self {
            every_units,
            every,
            last_position: position,
            last_at: now,
        }
    }

    fn due(&self, position: u64, now: Instant) -> bool {
        position.saturating_sub(self.last_position) >= self.every_units
            || now.duration_since(self.last_at) >= self.every
    }

    fn printed(&mut self, position: u64, now: Instant) {
        self.last_position = position;
        self.last_at = now;
    }
}

/// The UTC time of day, `12:03:04Z` (UTC: the standard library knows no time zones, and a
/// cluster's logs are usually read against UTC anyway).
fn clock(now: SystemTime) -> String {
    let seconds = now.duration_since(UNIX_EPOCH).map_or(0, |d| d.as_secs()) % 86_400;
    format!(
        "{:02}:{:02}:{:02}Z",
        seconds / 3600,
        seconds % 3600 / 60,
        seconds % 60
    )
}

/// A duration as a person reads it: `42s`, `1m48s`, `2h05m`.
fn short_duration(seconds: f64) -> String {
    let seconds = if seconds.is_finite() {
        seconds.max(0.0)
    } else {
        0.0
    };
    let whole = seconds.round() as u64;
    if seconds < 10.0 {
        format!("{seconds:.1}s")
    } else if whole < 60 {
        format!("{whole}s")
    } else if whole < 3600 {
        format!("{}m{:02}s", whole / 60, whole % 60)
    } else {
        format!("{}h{:02}m", whole / 3600, whole % 3600 / 60)
    }
}

/// A rate with three significant digits or so: `0.52`, `32.4`, `310`.
fn rate(per_second: f64) -> String {
    if per_second >= 100.0 {
        format!("{per_second:.0}")
    } else if per_second >= 10.0 {
        format!("{per_second:.1}")
    } else {
        format!("{per_second:.2}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_read_as_seconds_minutes_or_hours() {
        assert_eq!(short_duration(3.12), "3.1s");
        assert_eq!(short_duration(42.4), "42s");
        assert_eq!(short_duration(108.0), "1m48s");
        assert_eq!(short_duration(7500.0), "2h05m");
        assert_eq!(short_duration(f64::INFINITY), "0.0s");
        assert_eq!(short_duration(-1.0), "0.0s");
    }

    #[test]
    fn rates_keep_about_three_digits() {
        assert_eq!(rate(0.523), "0.52");
        assert_eq!(rate(32.44), "32.4");
        assert_eq!(rate(310.2), "310");
    }

    #[test]
    fn the_clock_is_the_utc_time_of_day() {
        let t = UNIX_EPOCH + Duration::from_secs(3 * 86_400 + 12 * 3600 + 3 * 60 + 4);
        assert_eq!(clock(t), "12:03:04Z");
    }

    #[test]
    fn a_line_is_due_after_enough_units_or_enough_time() {
        let start = Instant::now();
        let mut cadence = Cadence::new(500, Duration::from_secs(30), 0, start);
        assert!(!cadence.due(499, start + Duration::from_secs(29)));
        assert!(cadence.due(500, start));
        assert!(cadence.due(1, start + Duration::from_secs(30)));
        cadence.printed(500, start + Duration::from_secs(10));
        assert!(!cadence.due(999, start + Duration::from_secs(39)));
        assert!(cadence.due(1000, start + Duration::from_secs(11)));
        // Pools count by time alone.
        let by_time = Cadence::new(u64::MAX, Duration::from_secs(30), 0, start);
        assert!(!by_time.due(1_000_000, start + Duration::from_secs(29)));
    }

    #[test]
    fn log_seconds_must_be_positive() {
        assert_eq!(positive_seconds("2.5"), Ok(2.5));
        for bad in ["0", "-1", "inf", "NaN", "soon"] {
            assert!(positive_seconds(bad).is_err(), "{bad}");
        }
    }
}
