//! navifleet-dataset: episodes on disk and the training samples built from them.
//!
//! # Layout
//!
//! ```text
//! error.rs            Error + Result: the one error type of the crate
//! limits.rs           ReadLimits: caps on every size read from disk
//! fsutil.rs           atomic file replacement (temp, fsync, rename, fsync dir)
//! files.rs            episode files under data directories, content hashes (shards)
//! image_io.rs         bounded JPEG/PNG decoding, JPEG encoding
//! mcapio/             bounded MCAP reading: record parsing, chunks, file scan, random access
//! episode/            episode files (MCAP, ROS 2 profile)
//!   schemas.rs          .msg texts and channel QoS metadata
//!   cdr.rs              ROS 2 message structs and CDR encoding
//!   meta.rs             EpisodeMeta: provenance record, format version
//!   frame.rs            EpisodeStep (written) and Frame (read)
//!   writer.rs           EpisodeWriter: streaming, crash-tolerant
//!   reader.rs           EpisodeReader: index on open, JPEGs on demand
//!   recover.rs          recover(): rebuild a cut-off file from its complete chunks
//! transform.rs        reference image transform: 4:3 centre crop, bicubic resize, CHW
//! resize.rs           Pillow-exact bicubic resampling (8-bit RGB)
//! camera.rs           FrameTransform: camera frames → model inputs (+ the recorded JPEG), for
//!                     the agent and the evaluation worker alike
//! actions.rs          action geometry (robot frame, direction class) and normalisation
//! sample.rs           SampleConfig, Sample, plan(): one sample exactly as the reference
//! index.rs            DatasetIndex: samples and goal frames over episodes, no images
//! cache.rs            byte-budgeted LRU of decoded frames
//! wire.rs             (feature `wire`) Sample::into_wire: the data plane's wire layout
//! env_image.rs        (feature `wire`) decode_env_image: environment-protocol images → RGB8
//! dataset.rs          Dataset: len(), get(index, epoch), fork() per thread
//! import/             outside data in: GNM folders (gnm.rs, pickle.rs, numpy.rs), ROS 2 bags
//!                     (rosbag/, resample.rs)
//! ```
//!
//! Typical use: the fleet agent records with [`EpisodeWriter`] (and runs [`recover`] on a
//! `.partial` left by a crash), importers turn GNM folders and ROS 2 bags into episodes
//! ([`import`]), the worker opens a [`Dataset`] over its episode files and serves
//! [`Dataset::get`], the trainer plans and accounts with [`DatasetIndex`].
//!
//! Every size read from a file is checked against [`ReadLimits`] before allocation; corrupt
//! input gives an [`Error`], never a panic.
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod actions;
mod cache;
pub mod camera;
mod dataset;
#[cfg(feature = "wire")]
pub mod env_image;
mod error;
mod files;
mod fsutil;
pub mod image_io;
mod index;
mod limits;
mod mcapio;
pub mod resize;
pub mod sample;
pub mod transform;
#[cfg(feature = "wire")]
mod wire;

pub mod episode;
pub mod import;

pub use dataset::{Dataset, DatasetConfig};
pub use episode::{
    Cmd, ControlSource, EpisodeMeta, EpisodeReader, EpisodeStep, EpisodeWriter, FORMAT_VERSION, FinishedEpisode, Frame,
    Odom, Outcome, PolicyOutput, RecordingState, RecoveryReport, Source, WriterConfig, recover, recover_to,
};
pub use error::{Error, Result};
pub use files::{EPISODE_EXTENSION, EpisodeFiles, MAX_EPISODE_FILES, file_sha256, find_episodes};
pub use fsutil::{PARTIAL_SUFFIX, try_lock_file, write_atomic};
pub use index::{DatasetIndex, EpisodeInfo};
pub use limits::ReadLimits;
pub use sample::{Sample, SampleConfig, SampleId, SamplePlan};
pub use transform::ImageSize;
