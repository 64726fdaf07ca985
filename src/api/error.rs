//! The one mapping of [`AppError`] to HTTP and the one to gRPC status codes.

use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

use crate::app::AppError;

/// HTTP status of each error (exhaustive: a new variant must be mapped here).
pub fn http_status(e: &AppError) -> StatusCode {
    match e {
        AppError::NotFound { .. } => StatusCode::NOT_FOUND,
        AppError::BadInput { .. } => StatusCode::BAD_REQUEST,
        AppError::TooLarge { .. } => StatusCode::PAYLOAD_TOO_LARGE,
        AppError::QueueFull { .. } => StatusCode::TOO_MANY_REQUESTS,
        AppError::Conflict { .. } => StatusCode::CONFLICT,
        AppError::Unauthorized => StatusCode::UNAUTHORIZED,
        AppError::Unavailable { .. } => StatusCode::SERVICE_UNAVAILABLE,
        AppError::Internal { .. } => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// gRPC status of each error (exhaustive).
pub fn grpc_status(e: &AppError) -> tonic::Status {
    if let AppError::Internal { message } = e {
        tracing::error!("internal error: {message}");
    }
    let msg = e.to_string();
    match e {
        AppError::NotFound { .. } => tonic::Status::not_found(msg),
        AppError::BadInput { .. } => tonic::Status::invalid_argument(msg),
        AppError::TooLarge { .. } => tonic::Status::resource_exhausted(msg),
        AppError::QueueFull { .. } => tonic::Status::resource_exhausted(msg),
        AppError::Conflict { .. } => tonic::Status::failed_precondition(msg),
        AppError::Unauthorized => tonic::Status::unauthenticated(msg),
        AppError::Unavailable { .. } => tonic::Status::unavailable(msg),
        AppError::Internal { .. } => tonic::Status::internal(msg),
    }
}

/// The JSON error body: `{"error": {"code", "message", "details"}}`.
#[derive(Debug, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: ErrorInfo,
}

#[derive(Debug, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct ErrorInfo {
    pub code: String,
    pub message: String,
    #[schema(value_type = Object)]
    pub details: serde_json::Value,
}

/// Wrapper so handlers can return `Result<_, ApiError>`.
#[derive(Debug)]
pub struct ApiError(pub AppError);

impl<E: Into<AppError>> From<E> for ApiError {
    fn from(e: E) -> Self {
        ApiError(e.into())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let e = self.0;
        if let AppError::Internal { message } = &e {
            tracing::error!("internal error: {message}");
        }
        let status = http_status(&e);
        let body = ErrorBody {
            error: ErrorInfo {
                code: e.code().into(),
                message: e.to_string(),
                details: e.details(),
            },
        };
        let mut resp = (status, Json(body)).into_response();
        if matches!(e, AppError::QueueFull { .. }) {
            resp.headers_mut()
                .insert("retry-after", axum::http::HeaderValue::from_static("5"));
        }
        if matches!(e, AppError::Unauthorized) {
            resp.headers_mut().insert(
                "www-authenticate",
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        resp
    }
}
