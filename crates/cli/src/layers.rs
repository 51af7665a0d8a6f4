//! The workspace's layering rule (docs/architecture.md, "Layers"), checked on every crate's
//! `Cargo.toml`: a crate's normal and build dependencies on other workspace crates lie in
//! strictly lower layers, so data flows one way and no crate reaches up or sideways.
//! Dev-dependencies are free (tests may simulate data or reach for fixtures).

use std::collections::BTreeMap;
use std::path::Path;

/// Every workspace crate and its layer, lowest first; a new crate must be placed here (and in
/// docs/architecture.md) before it builds a test.
const LAYERS: &[(&str, u8)] = &[
    ("stalefusion-geom", 0),
    ("stalefusion-config", 0),
    ("stalefusion-testkit", 0),
    ("stalefusion-kernels", 0),
    ("stalefusion-logs", 1),
    ("stalefusion-sim", 2),
    ("stalefusion-import", 2),
    ("stalefusion-data", 2),
    ("stalefusion-pillars", 3),
    ("stalefusion-yolox", 3),
    ("stalefusion-fusion", 3),
    ("stalefusion-dino", 3),
    ("stalefusion-eval", 3),
    ("stalefusion-train", 3),
    ("stalefusion-viz", 3),
    ("stalefusion-detector", 4),
    ("stalefusion-run", 5),
    ("stalefusion-bench", 5),
    ("stalefusion-cli", 6),
];

/// `(crate, [its workspace dependencies outside dev-dependencies])` of every crate under
/// `crates/`.
fn workspace_dependencies(root: &Path) -> Vec<(String, Vec<String>)> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(root.join("crates")).expect("crates/");
    for entry in entries {
        let manifest = entry.expect("entry").path().join("Cargo.toml");
        let Ok(text) = std::fs::read_to_string(&manifest) else {
            continue;
        };
        let doc: toml::Table =
            toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", manifest.display()));
        let name = doc["package"]["name"]
            .as_str()
            .expect("package.name")
            .to_owned();
        let mut deps = Vec::new();
        for section in ["dependencies", "build-dependencies"] {
            if let Some(table) = doc.get(section).and_then(|t| t.as_table()) {
                deps.extend(
                    table
                        .keys()
                        .filter(|k| k.starts_with("stalefusion-"))
                        .cloned(),
                );
            }
        }
        out.push((name, deps));
    }
    out.sort();
    out
}

/// The broken rules of `crates`, one line each.
fn violations(crates: &[(String, Vec<String>)]) -> Vec<String> {
    let layer: BTreeMap<&str, u8> = LAYERS.iter().copied().collect();
    let mut broken = Vec::new();
    for (name, deps) in crates {
        let Some(&own) = layer.get(name.as_str()) else {
            broken.push(format!(
                "{name} has no layer (add it to LAYERS and the docs)"
            ));
            continue;
        };
        for dep in deps {
            match layer.get(dep.as_str()) {
                Some(&l) if l < own => {}
                Some(&l) => broken.push(format!(
                    "{name} (layer {own}) depends on {dep} (layer {l}): only lower layers"
                )),
                None => broken.push(format!("{name} depends on {dep}, which has no layer")),
            }
        }
    }
    broken
}

#[test]
fn no_crate_depends_on_its_own_layer_or_above() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let crates = workspace_dependencies(&root);
    assert_eq!(
        crates.len(),
        LAYERS.len(),
        "every crate has a layer: {crates:?}"
    );
    let broken = violations(&crates);
    assert!(broken.is_empty(), "layering broken:\n{}", broken.join("\n"));
}

#[test]
fn the_rule_catches_a_dependency_upwards_and_sideways() {
    let dep = |name: &str, deps: &[&str]| {
        (
            name.to_owned(),
            deps.iter().map(|d| d.to_string()).collect::<Vec<_>>(),
        )
    };
    assert!(violations(&[dep("stalefusion-data", &["stalefusion-logs"])]).is_empty());
    let up = violations(&[dep("stalefusion-logs", &["stalefusion-data"])]);
    assert_eq!(up.len(), 1, "{up:?}");
    assert!(up[0].contains("stalefusion-logs (layer 1) depends on stalefusion-data"));
    let sideways = violations(&[dep("stalefusion-data", &["stalefusion-sim"])]);
    assert_eq!(sideways.len(), 1, "{sideways:?}");
    assert_eq!(violations(&[dep("stalefusion-new", &[])]).len(), 1);
}
