//! Validation helpers shared by the sensor configs: each names the field it rejects.

use super::*;

pub(crate) fn invalid(sensor: &str, field: &'static str, reason: &str) -> SensorConfigError {
    SensorConfigError::Invalid {
        sensor: sensor.to_string(),
        field,
        reason: reason.to_string(),
    }
}

/// Validation helpers: each checks one field and names it in the error.
pub(crate) struct Check<'a>(pub &'a str);

impl Check<'_> {
    pub(crate) fn name(&self) -> Result<(), SensorConfigError> {
        let ok = !self.0.is_empty()
            && self
                .0
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_');
        if ok {
            Ok(())
        } else {
            Err(invalid(self.0, "name", "must be non-empty [A-Za-z0-9_]"))
        }
    }

    pub(crate) fn positive(&self, field: &'static str, v: f64) -> Result<(), SensorConfigError> {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(invalid(
                self.0,
                field,
                &format!("must be a finite number > 0 (got {v})"),
            ))
        }
    }

    pub(crate) fn non_negative(
        &self,
        field: &'static str,
        v: f64,
    ) -> Result<(), SensorConfigError> {
        if v.is_finite() && v >= 0.0 {
            Ok(())
        } else {
            Err(invalid(
                self.0,
                field,
                &format!("must be a finite number >= 0 (got {v})"),
            ))
        }
    }

    pub(crate) fn range(
        &self,
        field: &'static str,
        v: f64,
        lo: f64,
        hi: f64,
    ) -> Result<(), SensorConfigError> {
        if v.is_finite() && (lo..=hi).contains(&v) {
            Ok(())
        } else {
            Err(invalid(
                self.0,
                field,
                &format!("must lie in [{lo}, {hi}] (got {v})"),
            ))
        }
    }

    pub(crate) fn count(
        &self,
        field: &'static str,
        v: u32,
        lo: u32,
        hi: u32,
    ) -> Result<(), SensorConfigError> {
        if (lo..=hi).contains(&v) {
            Ok(())
        } else {
            Err(invalid(
                self.0,
                field,
                &format!("must lie in [{lo}, {hi}] (got {v})"),
            ))
        }
    }
}
