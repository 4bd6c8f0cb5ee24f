//! Initial states checked before a rollout: every value finite, and finite once moved into the
//! model's `f32` coordinates.
//!
//! [`InContextMethod`](crate::InContextMethod) takes a state `x` in as `((x - x*) as f32) / s`
//! (`x*` the shift of a model trained on a shifted pool, `s` its state scale). A value such as
//! `1e39` is finite in `f64` but becomes `inf` there, so a caller that rolls out many states a
//! chunk at a time would find it only inside its chunk, after the work of the chunks before
//! it. [`ModelRange`] refuses it up front, with the limit the value broke.

use lilad_lyapunov::TrainedModel;

/// How the model takes a state in: shifted by its pool's `x*` (when it has one), cast to `f32`,
/// divided by its state scale.
///
/// # Shapes
/// `shift` and `scale` hold `d` values; a checked state holds `d` values.
pub struct ModelRange<'a> {
    /// The model's `x*` ([`TrainedModel`]'s `info.shift`).
    pub shift: Option<&'a [f64]>,
    /// The model's state scale `s`.
    pub scale: &'a [f32],
}

impl<'a> ModelRange<'a> {
    /// The range of `model`, for states in the recorded coordinates (its shift applied).
    pub fn of(model: &'a TrainedModel) -> Self {
        Self {
            shift: model.info.shift.as_deref(),
            scale: &model.scale().scale,
        }
    }

    /// Why value `v` of coordinate `k` cannot start a rollout, if it cannot. The arithmetic is
    /// the method's: `(v - x*_k) as f32`, then `/ s_k` in `f32`.
    pub fn refuse(&self, k: usize, v: f64) -> Option<String> {
        if !v.is_finite() {
            return Some("not a finite number".into());
        }
        let x = match self.shift {
            Some(shift) => (v - shift[k]) as f32,
            None => v as f32,
        };
        if (x / self.scale[k]).is_finite() {
            return None;
        }
        let (s, limit) = (
            self.scale[k],
            f64::from(f32::MAX) * f64::from(self.scale[k]),
        );
        Some(match self.shift {
            Some(shift) => format!(
                "beyond the model's float32 range once shifted by its x* ({}) and divided by \
                 its state scale ({s}): |x - x*| must stay below about {limit:.3e}",
                shift[k]
            ),
            None => format!(
                "beyond the model's float32 range once divided by its state scale ({s}): |x| \
                 must stay below about {limit:.3e}"
            ),
        })
    }

    /// `state` (`[d]`) refused at its first bad value: `place(k)` names where value `k` is and
    /// `fix` says what to do. The message reads `{place}: {value} is {why}; {fix}`.
    pub fn check(
        &self,
        state: &[f64],
        place: impl Fn(usize) -> String,
        fix: &str,
    ) -> Result<(), String> {
        for (k, &v) in state.iter().enumerate() {
            if let Some(why) = self.refuse(k, v) {
                return Err(format!("{}: {} is {why}; {fix}", place(k), number(v)));
            }
        }
        Ok(())
    }
}

/// `v` as a person writes it: `0.25`, `1e39`.
pub fn number(v: f64) -> String {
    if v != 0.0 && !(1e-5..1e16).contains(&v.abs()) {
        format!("{v:e}")
    } else {
        v.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_value_beyond_float32_once_scaled_is_refused_with_its_limit() {
        let scale = [0.5_f32, 2.0];
        let range = ModelRange {
            shift: None,
            scale: &scale,
        };
        // 2e38 / 0.5 = 4e38 > f32::MAX; 2e38 / 2 is within.
        assert!(range.refuse(1, 2e38).is_none());
        let why = range.refuse(0, 2e38).unwrap();
        assert!(why.contains("1.701e38"), "{why}");
        let err = range
            .check(&[2e38, 0.0], |k| format!("x0: column {k}"), "fix it")
            .unwrap_err();
        assert_eq!(
            err,
            format!("x0: column 0: 2e38 is {why}; fix it"),
            "the message names the place, the value and the fix"
        );
        assert_eq!(
            range.refuse(1, f64::NAN).as_deref(),
            Some("not a finite number")
        );
    }

    #[test]
    fn the_shift_is_subtracted_before_the_cast() {
        let (scale, shift) = ([1.0_f32], [1e39_f64]);
        let range = ModelRange {
            shift: Some(&shift),
            scale: &scale,
        };
        // 1e39 alone overflows f32, 1e39 - x* does not.
        assert!(range.refuse(0, 1e39).is_none());
        assert!(range.refuse(0, 0.0).unwrap().contains("x*"));
    }
}
