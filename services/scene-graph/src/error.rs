//! Errors of the scene-graph service.

use domain::ServiceError;

#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("invalid argument `{field}`: {message}")]
    InvalidArgument { field: String, message: String },
    #[error("graph not found: {0}")]
    GraphNotFound(u64),
    #[error("node not found: {0}")]
    NodeNotFound(u64),
    #[error(transparent)]
    Model(#[from] models::ModelError),
    #[error("text encoder: {0}")]
    Encoder(String),
}

impl GraphError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> Self {
        GraphError::InvalidArgument { field: field.into(), message: message.into() }
    }
}

impl From<candle::Error> for GraphError {
    fn from(e: candle::Error) -> Self {
        GraphError::Encoder(e.to_string())
    }
}

impl From<GraphError> for ServiceError {
    fn from(e: GraphError) -> Self {
        match e {
            GraphError::InvalidArgument { field, message } => ServiceError::InvalidArgument { field, message },
            GraphError::GraphNotFound(id) => ServiceError::NotFound { kind: "graph", name: id.to_string() },
            GraphError::NodeNotFound(id) => ServiceError::NotFound { kind: "node", name: id.to_string() },
            GraphError::Model(m) => ServiceError::Unavailable(m.to_string()),
            GraphError::Encoder(m) => ServiceError::Internal(m),
        }
    }
}

pub type Result<T, E = GraphError> = std::result::Result<T, E>;
