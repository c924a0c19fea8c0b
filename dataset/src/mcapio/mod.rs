//! Bounded MCAP reading shared by the episode reader, crash recovery and bag import.
//!
//! Writing uses the `mcap` crate; reading is done here because every length in a file that
//! may be cut off, corrupt or hostile has to be checked before anything is allocated.

pub(crate) mod chunk;
pub(crate) mod fetch;
pub(crate) mod records;
pub(crate) mod scan;

pub(crate) use fetch::Fetcher;
pub(crate) use scan::{Item, MsgLoc, ScanEnd, scan};
