//! Files laid out differently from what navifleet writes (no chunks, lz4, uncompressed) read
//! the same, so bags from other writers and re-packed episodes work.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests may panic on failure

mod common;

use std::collections::HashMap;
use std::path::Path;

use navifleet_dataset::import::{RosbagImportConfig, import_rosbag};
use navifleet_dataset::{EpisodeReader, WriterConfig};

/// Re-writes `src` message by message with other MCAP options.
fn repack(src: &Path, dst: &Path, chunks: bool, compression: Option<mcap::Compression>) {
    let bytes = std::fs::read(src).unwrap();
    let file = std::io::BufWriter::new(std::fs::File::create(dst).unwrap());
    let mut w =
        mcap::WriteOptions::new().profile("ros2").use_chunks(chunks).compression(compression).create(file).unwrap();
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    for idx in &summary.metadata_indexes {
        w.write_metadata(&mcap::read::metadata(&bytes, idx).unwrap()).unwrap();
    }
    let mut ids = HashMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let ch = m.channel.clone();
        let id = *ids.entry(ch.id).or_insert_with(|| {
            let s = ch.schema.as_ref().unwrap();
            let sid = w.add_schema(&s.name, &s.encoding, &s.data).unwrap();
            w.add_channel(sid, &ch.topic, &ch.message_encoding, &ch.metadata).unwrap()
        });
        let h = mcap::records::MessageHeader {
            channel_id: id,
            sequence: m.sequence,
            log_time: m.log_time,
            publish_time: m.publish_time,
        };
        w.write_to_known_channel(&h, &m.data).unwrap();
    }
    w.finish().unwrap();
}

#[test]
fn unchunked_lz4_and_uncompressed_files_read_alike() {
    let dir = tempfile::tempdir().unwrap();
    let src = common::write_episode(dir.path(), "orig", &common::arc_steps(14, 64, 48), WriterConfig::default());
    let mut orig = EpisodeReader::open(&src).unwrap();
    let layouts = [("plain", false, None), ("lz4", true, Some(mcap::Compression::Lz4)), ("raw", true, None)];
    for (name, chunks, compression) in layouts {
        let dst = dir.path().join(format!("{name}.mcap"));
        repack(&src, &dst, chunks, compression);
        let mut r = EpisodeReader::open(&dst).unwrap();
        assert_eq!(r.len(), 14, "{name}");
        // Backwards, so the unchunked path fetches records at scattered offsets.
        for i in (0..14).rev() {
            assert_eq!(r.frames()[i], orig.frames()[i], "{name} frame {i}");
            assert_eq!(r.jpeg(i).unwrap(), orig.jpeg(i).unwrap(), "{name} jpeg {i}");
        }
        let out = dir.path().join(format!("out-{name}"));
        std::fs::create_dir_all(&out).unwrap();
        let cfg = RosbagImportConfig { min_frames: 4, ..RosbagImportConfig::new(0.25) };
        let eps = import_rosbag(&dst, &out, &cfg).unwrap();
        assert_eq!(eps.iter().map(|e| e.frames).sum::<usize>(), 14, "{name}");
    }
}
