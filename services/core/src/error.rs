//! The error every service trait returns. Each variant maps onto one gRPC status code.

/// An error from a SageNav service, in-process or remote.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ServiceError {
    /// The request is malformed; `field` names the offending field.
    #[error("invalid argument `{field}`: {message}")]
    InvalidArgument { field: String, message: String },
    /// A named thing (scene, session, episode) does not exist.
    #[error("{kind} not found: {name}")]
    NotFound { kind: &'static str, name: String },
    /// The request is valid but not allowed in the current state (e.g. a step after Done).
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// The service (or one it depends on) cannot be reached.
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// The call ran out of time.
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// A bug or broken invariant; the message is for logs, not for users.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServiceError {
    /// An `InvalidArgument` naming `field`.
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self::InvalidArgument { field: field.into(), message: message.into() }
    }
}

/// Result alias for service calls.
pub type Result<T, E = ServiceError> = std::result::Result<T, E>;
