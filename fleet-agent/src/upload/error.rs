//! [`UploadError`]: why the upload service could not start.

/// Result alias of the upload service.
pub type Result<T, E = UploadError> = std::result::Result<T, E>;

/// Why [`Uploader::start`](super::Uploader::start) failed. Once running, the service does not
/// fail: each bad query, ack or disk error is logged, counted and answered or dropped.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum UploadError {
    /// A config field is out of range.
    #[error("upload config: {field} {reason}")]
    Config {
        /// The field.
        field: &'static str,
        /// What is wrong with it.
        reason: String,
    },
    /// Declaring a Zenoh entity failed.
    #[error(transparent)]
    Protocol(#[from] navifleet_protocol::Error),
    /// The service needs a tokio runtime (its replies and loop run on it).
    #[error("upload service: {0}")]
    Runtime(String),
}
