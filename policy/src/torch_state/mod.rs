//! Official PyTorch checkpoints in and out: NaviBridger's and NoMaD's `state_dict()` files.
//!
//! Users arrive with weights trained by the official code (or NoMaD's released `nomad.pth`);
//! this module turns such a file into a [`NaviBridge`](crate::NaviBridge) with the `reference`
//! architecture and back, with nothing guessed: [`keys`] says what every official key is here
//! (the renaming and the layout changes), [`file`] reads and writes the containers with bounds,
//! [`convert`] applies a state dict strictly and writes one out. The round trip official → ours
//! → official gives back every tensor bit for bit, the unused ones included.

pub mod convert;
pub mod file;
pub mod keys;
pub mod probe;

pub use convert::{Carried, Imported, export, import, import_cvae};
pub use file::{Container, StateDict, TorchTensor, read_state_dict, to_safetensors};
pub use keys::{Layout, OfficialKey, OfficialModel, Role, official_keys};
