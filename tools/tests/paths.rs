//! The shipped paths are exactly what their generator writes, and they load.

use std::process::Command;

#[test]
fn shipped_paths_match_their_generator() {
    let dir = std::env::temp_dir().join(format!("fkd_paths_{}", std::process::id()));
    let out = Command::new(env!("CARGO_BIN_EXE_fkd-paths"))
        .args(["generate", "--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().join("paths");
    for name in ["rounded_rectangle.csv", "figure8.csv"] {
        let shipped = std::fs::read_to_string(repo.join(name)).unwrap();
        let generated = std::fs::read_to_string(dir.join(name)).unwrap();
        assert_eq!(shipped, generated, "paths/{name} differs from `fkd-paths generate`; regenerate it");
        let p = fkd_common::geometry::Path::from_csv(&repo.join(name), 0.05).unwrap();
        assert!(p.closed && p.length > 20.0);
    }
    let _ = std::fs::remove_dir_all(dir);
}
