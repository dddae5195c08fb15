//! The range checks every section's `validate` is written with; each
//! error names the field.

use shm_types::MAX_OBSTACLES;

use super::ConfigError;

/// Checks an obstacle count against the payload's capacity.
pub fn check_obstacle_count(field: &'static str, n: usize) -> Result<(), ConfigError> {
    if n == 0 || n > MAX_OBSTACLES {
        return invalid(
            field,
            format!("must be between 1 and {MAX_OBSTACLES} (the trajectory payload's capacity), got {n}"),
        );
    }
    Ok(())
}

pub(crate) fn invalid(field: &'static str, problem: impl Into<String>) -> Result<(), ConfigError> {
    Err(ConfigError::Invalid {
        field,
        problem: problem.into(),
    })
}

pub(crate) fn finite(field: &'static str, v: f32) -> Result<(), ConfigError> {
    if !v.is_finite() {
        return invalid(field, format!("must be a finite number, got {v}"));
    }
    Ok(())
}

pub(crate) fn positive(field: &'static str, v: f32) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v <= 0.0 {
        return invalid(field, format!("must be positive, got {v}"));
    }
    Ok(())
}

pub(crate) fn non_negative(field: &'static str, v: f32) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v < 0.0 {
        return invalid(field, format!("must not be negative, got {v}"));
    }
    Ok(())
}

pub(crate) fn at_least_one(field: &'static str, v: usize) -> Result<(), ConfigError> {
    if v == 0 {
        return invalid(field, "must be at least 1, got 0");
    }
    Ok(())
}

pub(crate) fn unit_interval(field: &'static str, v: f32) -> Result<(), ConfigError> {
    finite(field, v)?;
    if !(0.0..=1.0).contains(&v) {
        return invalid(field, format!("must lie in [0, 1], got {v}"));
    }
    Ok(())
}

pub(crate) fn inside_map(field: &'static str, v: f32, limit: f32) -> Result<(), ConfigError> {
    finite(field, v)?;
    if v.abs() >= limit {
        return invalid(
            field,
            format!("must lie inside the map (|value| < world.map_limit = {limit}), got {v}"),
        );
    }
    Ok(())
}
