//! rosbag2 bags beyond a single `.mcap`: bag folders (`metadata.yaml` + `sqlite3` or `mcap`
//! storage, one or several files) and bare `.db3` files.
//!
//! The bags are written by the `rosbags` Python package (`tests-py/write_rosbag2.py`); those
//! tests skip loudly without it and fail with NAVIFLEET_REQUIRE_PY=1. The refusals of hostile
//! sqlite3 files that need no real bag are built here with rusqlite and always run.

#![allow(clippy::unwrap_used, clippy::expect_used)] // a panic is how a test reports failure

mod common;

use std::path::{Path, PathBuf};

use navifleet_dataset::import::{ImportedEpisode, RosbagImportConfig, import_rosbag};
use navifleet_dataset::{EpisodeReader, Error, ReadLimits, file_sha256};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// rosbags (and numpy, ruamel.yaml, which it brings) for the bag-writing fixture.
fn rosbags_ready(test: &str) -> bool {
    common::python_has(test, "rosbags.rosbag2, rosbags.typesys, numpy, ruamel.yaml", "rosbags==0.11.9")
}

/// `write_rosbag2.py OUT STORAGE LAYOUT CAMERA JPEG`: a bag folder written by rosbags.
fn write_bag(dir: &Path, storage: &str, layout: &str, camera: &str) -> PathBuf {
    let jpeg = dir.join("frame.jpg");
    if !jpeg.exists() {
        std::fs::write(&jpeg, common::synthetic_jpeg(160, 120, 5)).unwrap();
    }
    let out = dir.join(format!("{storage}_{layout}_{camera}"));
    let args = [out.as_os_str(), storage.as_ref(), layout.as_ref(), camera.as_ref(), jpeg.as_os_str()];
    common::run_python("write_rosbag2.py", &args);
    out
}

fn import(bag: &Path, out: &Path, config: &RosbagImportConfig) -> navifleet_dataset::Result<Vec<ImportedEpisode>> {
    std::fs::create_dir_all(out).unwrap();
    import_rosbag(bag, out, config)
}

/// The file names in `dir`, sorted.
fn names(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    v.sort();
    v
}

/// What write_rosbag2.py recorded (the motion of write_rosbag.py): a 2 m circle at 0.2 rad/s,
/// camera gap [4 s, 6 s) so two episodes of 20 and 17 ticks at 4 Hz, commands from 5 ms after
/// the first tick.
fn check_episodes(what: &str, eps: &[ImportedEpisode], camera: &str, jpeg: &[u8]) {
    let counts: Vec<usize> = eps.iter().map(|e| e.frames).collect();
    assert_eq!(counts, vec![20, 17], "{what}");
    for (ep, t_start) in eps.iter().zip([0.0, 6.0]) {
        let mut r = EpisodeReader::open(&ep.path).unwrap();
        assert_eq!(r.meta().source, navifleet_dataset::Source::RosbagImport, "{what}");
        let t0 = 1_700_000_000_000_000_000u64;
        for (i, f) in r.frames().iter().enumerate() {
            let t_s = t_start + i as f64 * 0.25;
            assert_eq!(f.stamp_ns, t0 + (t_s * 1e9).round() as u64, "{what} stamp {i}");
            let a = 0.2 * t_s;
            let (x, y) = (2.0 * a.sin(), 2.0 * (1.0 - a.cos()));
            assert!((f.odom.x - x).abs() < 1e-3 && (f.odom.y - y).abs() < 1e-3, "{what} pose {i}: {:?}", f.odom);
            assert!((f.odom.yaw - a).abs() < 1e-9, "{what} yaw {i}");
            assert!((f.odom.linear_x - 0.4).abs() < 1e-12, "{what} odom twist {i}");
            if t_s > 0.0 {
                let cmd = f.cmd.expect("cmd_vel imported");
                assert!((cmd.linear_x - 0.4).abs() < 1e-12 && (cmd.angular_z - 0.2).abs() < 1e-12, "{what}");
            } else {
                assert!(f.cmd.is_none(), "{what}");
            }
        }
        if camera == "compressed" {
            assert_eq!(r.jpeg(0).unwrap(), jpeg, "{what}: JPEGs pass through unchanged");
        } else {
            let img = r.rgb(0).unwrap();
            assert_eq!(img.dimensions(), (64, 48), "{what}");
            let p = img.get_pixel(10, 10).0;
            for (c, want) in [200, 30, 60].into_iter().enumerate() {
                assert!((p[c] as i32 - want).abs() <= 6, "{what}: {p:?}");
            }
        }
    }
}

#[test]
fn rosbag2_folders_and_db3_files_written_by_rosbags_are_imported() {
    if !rosbags_ready("rosbag2_folders_and_db3_files_written_by_rosbags_are_imported") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let jpeg = common::synthetic_jpeg(160, 120, 5);
    let config = RosbagImportConfig::new(0.12);
    for (storage, layout, camera) in [
        ("sqlite3", "single", "compressed"),
        ("mcap", "single", "rgb8"),
        ("sqlite3", "split", "rgb8"),
        ("mcap", "split", "compressed"),
    ] {
        let what = format!("{storage} {layout} {camera}");
        let bag = write_bag(dir.path(), storage, layout, camera);
        let name = bag.file_name().unwrap().to_string_lossy().into_owned();
        let ext = if storage == "sqlite3" { "db3" } else { "mcap" };
        let storage_files = if layout == "single" {
            vec![format!("{name}.{ext}")]
        } else {
            vec![format!("{name}_0.{ext}"), format!("{name}_1.{ext}")]
        };
        let mut files = storage_files.clone();
        files.push("metadata.yaml".into());
        files.sort();
        assert_eq!(names(&bag), files, "{what}: rosbags wrote a bag folder");
        let hashes: Vec<_> = files.iter().map(|f| file_sha256(&bag.join(f)).unwrap()).collect();
        let out = dir.path().join(format!("out_{name}"));
        let eps = import(&bag, &out, &config).unwrap();
        check_episodes(&what, &eps, camera, &jpeg);
        assert_eq!(eps[0].episode_id, format!("rosbag/{name}/seg000"), "{what}");
        let after: Vec<_> = files.iter().map(|f| file_sha256(&bag.join(f)).unwrap()).collect();
        assert_eq!(hashes, after, "{what}: the bag is not modified");
        assert_eq!(names(&bag), files, "{what}: nothing is left next to the bag (no -journal, -wal, -shm)");
        if layout == "split" {
            // The folder's metadata.yaml stands for the folder.
            let eps =
                import(&bag.join("metadata.yaml"), &dir.path().join(format!("out_{name}_yaml")), &config).unwrap();
            check_episodes(&format!("{what} (metadata.yaml)"), &eps, camera, &jpeg);
            assert_eq!(eps[0].episode_id, format!("rosbag/{name}/seg000"), "{what}");
        } else {
            // The storage file alone is a bag too: a bare .db3 (or .mcap).
            let file = bag.join(&storage_files[0]);
            let eps = import(&file, &dir.path().join(format!("out_{name}_file")), &config).unwrap();
            check_episodes(&format!("{what} (bare file)"), &eps, camera, &jpeg);
            assert_eq!(eps[0].episode_id, format!("rosbag/{name}/seg000"), "{what}");
        }
    }
}

/// Rewrites `metadata.yaml` of `bag` with `edit`.
fn edit_metadata(bag: &Path, edit: impl Fn(&str) -> String) {
    let p = bag.join("metadata.yaml");
    let text = std::fs::read_to_string(&p).unwrap();
    let new = edit(&text);
    assert_ne!(new, text, "the edit changed nothing");
    std::fs::write(&p, new).unwrap();
}

/// Copies the bag folder `src` to `dst` (files only).
fn copy_bag(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for f in names(src) {
        std::fs::copy(src.join(&f), dst.join(&f)).unwrap();
    }
}

#[test]
fn hostile_rosbag2_folders_and_db3_files_are_refused() {
    if !rosbags_ready("hostile_rosbag2_folders_and_db3_files_are_refused") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let config = RosbagImportConfig::new(0.12);
    let good = write_bag(dir.path(), "sqlite3", "single", "compressed");
    let db3_name = format!("{}.db3", good.file_name().unwrap().to_string_lossy());
    let out = dir.path().join("out");
    let expect = |bag: &Path, config: &RosbagImportConfig, want: &str| {
        let err = import(bag, &out, config).unwrap_err().to_string();
        assert!(err.contains(want), "{}: want {want:?} in: {err}", bag.display());
        err
    };

    // metadata.yaml pointing out of the folder: the file exists one level up.
    let escape = dir.path().join("escape");
    copy_bag(&good, &escape);
    std::fs::copy(good.join(&db3_name), dir.path().join("x.db3")).unwrap();
    edit_metadata(&escape, |t| t.replace(&format!("- {db3_name}\n"), "- ../x.db3\n"));
    let err = expect(&escape, &config, "relative_file_paths[0] \"../x.db3\" leaves the bag folder");
    println!("../x.db3: {err}");

    let unknown = dir.path().join("unknown");
    copy_bag(&good, &unknown);
    edit_metadata(&unknown, |t| t.replace("storage_identifier: sqlite3", "storage_identifier: rosbag_v2"));
    let err = expect(&unknown, &config, "storage_identifier \"rosbag_v2\" is not supported (mcap or sqlite3");
    println!("unknown storage: {err}");

    // A field of the wrong type is named.
    let typed = dir.path().join("typed");
    copy_bag(&good, &typed);
    edit_metadata(&typed, |t| t.replace("version: 9", "version: nine"));
    let err = expect(&typed, &config, "version");
    println!("bad field: {err}");

    // Every message's size is checked (in SQL) before its blob is read.
    let small = RosbagImportConfig {
        limits: ReadLimits { max_message_bytes: 1000, ..ReadLimits::default() },
        ..RosbagImportConfig::new(0.12)
    };
    let err = import(&good, &out, &small).unwrap_err();
    assert!(matches!(err, Error::TooLarge { what: "message", limit: 1000, .. }), "{err}");
    println!("oversized data: {err}");

    // A copy cut off in the middle.
    let cut = dir.path().join("cut.db3");
    let bytes = std::fs::read(good.join(&db3_name)).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = expect(&cut, &config, "truncated");
    println!("truncated db3: {err}");
    std::fs::write(&cut, &bytes[..bytes.len() / 2 + 100]).unwrap();
    expect(&cut, &config, "truncated");

    // One file of a split bag is missing.
    let split = write_bag(dir.path(), "sqlite3", "split", "compressed");
    let second = format!("{}_1.db3", split.file_name().unwrap().to_string_lossy());
    std::fs::remove_file(split.join(&second)).unwrap();
    let err = expect(&split, &config, &format!("relative_file_paths[1] \"{second}\""));
    assert!(err.contains("does not exist"), "{err}");
    println!("missing file: {err}");

    // No metadata.yaml: not a bag folder.
    std::fs::remove_file(split.join("metadata.yaml")).unwrap();
    expect(&split, &config, "no metadata.yaml");

    // Damaged pages: an error or a (partial) import, never a panic, and never a changed file.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (mut errors, mut imports) = (0, 0);
    for k in 0..40 {
        let mut b = bytes.clone();
        for _ in 0..4 {
            let i = rng.random_range(0..b.len());
            b[i] ^= 1 << rng.random_range(0..8);
        }
        let p = dir.path().join(format!("flip{k}.db3"));
        std::fs::write(&p, &b).unwrap();
        let cfg = RosbagImportConfig { episode_prefix: Some(format!("f{k}")), ..RosbagImportConfig::new(0.12) };
        match import(&p, &out, &cfg) {
            Ok(_) => imports += 1,
            Err(_) => errors += 1,
        }
        assert_eq!(std::fs::read(&p).unwrap(), b, "opened read-only");
    }
    println!("bit flips: {errors} refused, {imports} imported");
}

/// A minimal rosbag2 sqlite3 schema (as rosbag2 and rosbags create it).
fn db3(path: &Path, topics: &[(i64, &str, &str, &str)]) -> rusqlite::Connection {
    let c = rusqlite::Connection::open(path).unwrap();
    c.execute_batch(
        "CREATE TABLE topics(id INTEGER PRIMARY KEY, name TEXT NOT NULL, type TEXT NOT NULL, \
         serialization_format TEXT NOT NULL, offered_qos_profiles TEXT NOT NULL);
         CREATE TABLE messages(id INTEGER PRIMARY KEY, topic_id INTEGER NOT NULL, timestamp INTEGER NOT NULL, \
         data BLOB NOT NULL);",
    )
    .unwrap();
    for (id, name, ty, fmt) in topics {
        c.execute("INSERT INTO topics VALUES (?1, ?2, ?3, ?4, '')", rusqlite::params![id, name, ty, fmt]).unwrap();
    }
    c
}

#[test]
fn hostile_db3_contents_are_refused_before_anything_is_allocated() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let limits = ReadLimits { max_message_bytes: 1 << 20, max_channels: 4, ..ReadLimits::default() };
    let config = RosbagImportConfig { limits: limits.clone(), ..RosbagImportConfig::new(0.25) };
    let cam = (1, "/camera", "sensor_msgs/msg/CompressedImage", "cdr");

    // A 64 MiB image blob (zeroblob: no memory here either) against a 1 MiB limit.
    let big = dir.path().join("big.db3");
    let c = db3(&big, &[cam]);
    c.execute("INSERT INTO messages VALUES (1, 1, 5, zeroblob(64 * 1024 * 1024))", []).unwrap();
    drop(c);
    let before = file_sha256(&big).unwrap();
    let err = import(&big, &out, &config).unwrap_err();
    assert!(
        matches!(err, Error::TooLarge { what: "message", size, limit, .. } if size == 64 << 20 && limit == 1 << 20),
        "{err}"
    );
    assert_eq!(file_sha256(&big).unwrap(), before, "opened read-only");
    // Exactly at the limit is read (its zeros decode as an image header; the bag has no odometry).
    let edge = dir.path().join("edge.db3");
    db3(&edge, &[cam]).execute("INSERT INTO messages VALUES (1, 1, 5, zeroblob(1024 * 1024))", []).unwrap();
    let err = import(&edge, &out, &config).unwrap_err().to_string();
    assert!(err.contains("no odometry topic"), "{err}");

    // Too many topics; a negative timestamp; a NULL payload; a payload that is no CDR.
    let many = dir.path().join("many.db3");
    let t: Vec<(i64, String)> = (1..=5).map(|i| (i, format!("/t{i}"))).collect();
    drop(db3(&many, &t.iter().map(|(i, n)| (*i, n.as_str(), "std_msgs/msg/String", "cdr")).collect::<Vec<_>>()));
    let err = import(&many, &out, &config).unwrap_err().to_string();
    assert!(err.contains("5 topics, more than the limit of 4"), "{err}");

    let neg = dir.path().join("neg.db3");
    db3(&neg, &[cam]).execute("INSERT INTO messages VALUES (1, 1, -5, x'00010000')", []).unwrap();
    let err = import(&neg, &out, &config).unwrap_err().to_string();
    assert!(err.contains("timestamp -5 is negative"), "{err}");

    let junk = dir.path().join("junk.db3");
    db3(&junk, &[cam]).execute("INSERT INTO messages VALUES (1, 1, 5, x'0001000005')", []).unwrap();
    let err = import(&junk, &out, &config).unwrap_err().to_string();
    assert!(err.contains("/camera"), "{err}");

    // Not rosbag2's tables; not SQLite at all; an empty file.
    let other = dir.path().join("other.db3");
    rusqlite::Connection::open(&other).unwrap().execute_batch("CREATE TABLE t(x);").unwrap();
    let err = import(&other, &out, &config).unwrap_err().to_string();
    assert!(err.contains("no `topics` table"), "{err}");
    let text = dir.path().join("text.db3");
    std::fs::write(&text, vec![b'x'; 4096]).unwrap();
    let err = import(&text, &out, &config).unwrap_err().to_string();
    assert!(err.contains("not an SQLite database"), "{err}");
    std::fs::write(&text, b"").unwrap();
    let err = import(&text, &out, &config).unwrap_err().to_string();
    assert!(err.contains("not an SQLite database"), "{err}");

    // Topics of other serialisations, or with no messages, are not a camera.
    let json = dir.path().join("json.db3");
    let c = db3(&json, &[(1, "/camera", "sensor_msgs/msg/CompressedImage", "json")]);
    c.execute("INSERT INTO messages VALUES (1, 1, 5, x'7b7d')", []).unwrap();
    drop(c);
    let err = import(&json, &out, &config).unwrap_err().to_string();
    assert!(err.contains("no image topic"), "{err}");

    // More messages than allowed, counted over every topic.
    let count = dir.path().join("count.db3");
    let c = db3(&count, &[(1, "/other", "std_msgs/msg/String", "cdr")]);
    for i in 0..5 {
        c.execute("INSERT INTO messages VALUES (?1, 1, 5, x'00')", [i]).unwrap();
    }
    drop(c);
    let few = RosbagImportConfig {
        limits: ReadLimits { max_messages: 4, ..limits.clone() },
        ..RosbagImportConfig::new(0.25)
    };
    let err = import(&count, &out, &few).unwrap_err().to_string();
    assert!(err.contains("more than 4 messages"), "{err}");
}
