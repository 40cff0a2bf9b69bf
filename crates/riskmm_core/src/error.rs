//! The one error type of the core. `python/mod.rs` maps each variant to a Python exception
//! (`InvalidArgument` → `ValueError`, `NonFinite` → `riskmm.errors.NonFiniteError`, a
//! `ValueError`, `InvalidType` → `TypeError`, `OutOfMemory` → `MemoryError`), so nothing a user
//! passes can end in a panic.

/// Errors of every op in the core. `arg` names the offending argument as the Python API calls it.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A value, shape or range is wrong (→ `ValueError`).
    #[error("{arg}: {msg}")]
    InvalidArgument { arg: &'static str, msg: String },
    /// An input that must be finite contains NaN or inf (→ `riskmm.errors.NonFiniteError`, a
    /// `ValueError` subclass, so that callers tell a diverged value from a wrong one by type).
    #[error("{arg}: {msg}")]
    NonFinite { arg: &'static str, msg: String },
    /// A dtype or kind is wrong (→ `TypeError`).
    #[error("{arg}: {msg}")]
    InvalidType { arg: &'static str, msg: String },
    /// An output would not fit in memory (→ `MemoryError`).
    #[error("{0}")]
    OutOfMemory(String),
}

impl Error {
    /// Shorthand for [`Error::InvalidArgument`].
    pub fn invalid(arg: &'static str, msg: impl Into<String>) -> Self {
        Error::InvalidArgument {
            arg,
            msg: msg.into(),
        }
    }

    /// Shorthand for [`Error::NonFinite`]; `msg` says where, e.g. `"contains NaN or inf"`.
    pub fn non_finite(arg: &'static str, msg: impl Into<String>) -> Self {
        Error::NonFinite {
            arg,
            msg: msg.into(),
        }
    }
}

/// Result alias used throughout the core.
pub type Result<T> = std::result::Result<T, Error>;
