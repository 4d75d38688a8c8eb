//! The layers of `ARCHITECTURE.md`, checked against the code: every `crate::` path in every
//! module of fr-core (its `.rs` file and its folder), comments left out. A module may import its
//! own layer or a lower one; kernels (layer 1) do not import each other; nothing but `io` itself
//! imports `io`; every module is in the table.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Imports allowed although the layers forbid them, as `(module, imported module)`, each with
/// the reason; remove an entry when its module is fixed. None today.
const EXCEPTIONS: &[(&str, &str)] = &[];

/// Names re-exported at the crate root, and the module that defines each.
const ROOT_ITEMS: &[(&str, &str)] = &[
    ("Error", "error"),
    ("Result", "error"),
    ("Mesh", "mesh"),
    ("Aabb", "mesh"),
    ("TextureRef", "mesh"),
    ("UvChannel", "mesh"),
    ("Progress", "lib"),
    ("VERSION", "lib"),
];

const KERNELS: usize = 1;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).to_path_buf()
}

/// Module → layer, from the ```` ```layers ```` block of ARCHITECTURE.md.
fn layers() -> BTreeMap<String, usize> {
    let doc = std::fs::read_to_string(root().join("../../ARCHITECTURE.md")).expect("ARCHITECTURE.md at the repository root");
    let block = doc.split("```layers\n").nth(1).and_then(|b| b.split("```").next()).expect("a ```layers block in ARCHITECTURE.md");
    let mut out = BTreeMap::new();
    for line in block.lines().filter(|l| !l.trim().is_empty()) {
        let (head, modules) = line.split_once(':').unwrap_or_else(|| panic!("layer line without `:`: {line}"));
        let layer: usize = head.split_whitespace().next().and_then(|n| n.parse().ok()).unwrap_or_else(|| panic!("layer line without a number: {line}"));
        for m in modules.split_whitespace() {
            assert!(out.insert(m.to_string(), layer).is_none(), "{m} is in two layers");
        }
    }
    out
}

/// fr-core's modules: `src/*.rs` (but `lib.rs`) with the files of their folder.
fn modules() -> BTreeMap<String, Vec<PathBuf>> {
    let src = root().join("src");
    let mut out: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    for e in std::fs::read_dir(&src).unwrap().map(|e| e.unwrap().path()) {
        let name = e.file_stem().unwrap().to_string_lossy().into_owned();
        if e.is_dir() {
            out.entry(name).or_default().extend(rs_files(&e));
        } else if e.extension().is_some_and(|x| x == "rs") && name != "lib" {
            out.entry(name).or_default().push(e);
        }
    }
    out
}

fn rs_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()) {
        if e.is_dir() {
            out.extend(rs_files(&e));
        } else if e.extension().is_some_and(|x| x == "rs") {
            out.push(e);
        }
    }
    out
}

/// The code of a file without `//` comments (doc comments included) and string literals.
fn code(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    for line in text.lines() {
        let mut in_str = false;
        let mut prev = ' ';
        let mut kept = String::new();
        let chars: Vec<char> = line.chars().collect();
        let mut i = 0;
        while i < chars.len() {
            let c = chars[i];
            if in_str {
                if c == '"' && prev != '\\' {
                    in_str = false;
                }
            } else if c == '"' {
                in_str = true;
            } else if c == '/' && chars.get(i + 1) == Some(&'/') {
                break;
            } else {
                kept.push(c);
            }
            prev = if prev == '\\' && c == '\\' { ' ' } else { c };
            i += 1;
        }
        out.push_str(&kept);
        out.push('\n');
    }
    out
}

/// The first path segment after each `crate::` (for `crate::{a::X, b}`, each item's).
fn imports(code: &str) -> BTreeSet<String> {
    let roots: BTreeMap<&str, &str> = ROOT_ITEMS.iter().copied().collect();
    let ident = |s: &str| s.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect::<String>();
    let mut out = BTreeSet::new();
    let mut add = |seg: String| {
        if seg.is_empty() || seg == "self" {
            return;
        }
        out.insert(roots.get(seg.as_str()).map_or(seg.clone(), |m| m.to_string()));
    };
    for (at, _) in code.match_indices("crate::") {
        if at > 0 && code[..at].ends_with(|c: char| c.is_alphanumeric() || c == '_' || c == '$') {
            continue; // `$crate::` or a longer identifier
        }
        let rest = code[at + "crate::".len()..].trim_start();
        if let Some(group) = rest.strip_prefix('{') {
            // Top-level items of the group.
            let (mut depth, mut item_start) = (0usize, true);
            for (i, c) in group.char_indices() {
                match c {
                    '{' => depth += 1,
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => item_start = true,
                    c if item_start && !c.is_whitespace() => {
                        item_start = false;
                        add(ident(&group[i..]));
                    }
                    _ => {}
                }
            }
        } else {
            add(ident(rest));
        }
    }
    out
}

#[test]
fn modules_import_only_their_layer_or_lower_and_nothing_imports_io() {
    let layers = layers();
    let modules = modules();
    let missing: Vec<&String> = modules.keys().filter(|m| !layers.contains_key(*m)).collect();
    assert!(missing.is_empty(), "modules missing from ARCHITECTURE.md's layers: {missing:?}");
    let stale: Vec<&String> = layers.keys().filter(|m| !modules.contains_key(*m)).collect();
    assert!(stale.is_empty(), "ARCHITECTURE.md lists modules that do not exist: {stale:?}");
    let layer_of = |m: &str| if m == "lib" { Some(0) } else { layers.get(m).copied() };
    let mut violations = Vec::new();
    let mut checked = 0;
    for (module, files) in &modules {
        let own = layers[module];
        for file in files {
            let text = std::fs::read_to_string(file).unwrap();
            for dep in imports(&code(&text)) {
                if dep == *module || EXCEPTIONS.contains(&(module.as_str(), dep.as_str())) {
                    continue;
                }
                checked += 1;
                let Some(l) = layer_of(&dep) else {
                    violations.push(format!("{}: imports `crate::{dep}`, which is no module", file.display()));
                    continue;
                };
                if l > own {
                    violations.push(format!("{}: `{module}` (layer {own}) imports `{dep}` (layer {l})", file.display()));
                } else if l == own && own == KERNELS {
                    violations.push(format!("{}: kernel `{module}` imports kernel `{dep}`", file.display()));
                }
                if dep == "io" {
                    violations.push(format!("{}: `{module}` imports `io` (only binaries do file I/O)", file.display()));
                }
            }
        }
    }
    assert!(violations.is_empty(), "layer violations:\n{}", violations.join("\n"));
    assert!(checked > 50, "only {checked} imports found: is the parser broken?");
}

#[test]
fn the_import_parser_reads_groups_paths_and_skips_comments() {
    let c = code(
        "use crate::{Error, bvh::{Bvh, Ray}, mesh::Aabb};\n// use crate::io;\nlet x = crate::tps::Tps::fit(); // crate::pipeline\nlet s = \"crate::refine\";\n",
    );
    let got: Vec<String> = imports(&c).into_iter().collect();
    assert_eq!(got, ["bvh", "error", "mesh", "tps"]);
}

/// Longest function body allowed in fr-core's library code (tests excepted), in lines from the
/// `fn` line to its closing brace: past it a function reads as a script, not as its steps.
const MAX_FUNCTION_LINES: usize = 100;

/// Every function of `text` (its code, comments and strings blanked) with its line count: from
/// a line starting with `fn` (after visibility and qualifiers) to the line closing its body,
/// braces counted. Stops at a `#[cfg(test)]` line (the test module at the end of a file).
fn function_lengths(text: &str) -> Vec<(String, usize, usize)> {
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    let is_fn = |l: &str| {
        let mut t = l.trim_start();
        for q in ["pub(crate) ", "pub(super) ", "pub ", "const ", "unsafe ", "async ", "extern \"C\" "] {
            t = t.strip_prefix(q).unwrap_or(t);
        }
        t.strip_prefix("fn ").map(|r| r.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect::<String>())
    };
    let mut i = 0;
    while i < lines.len() {
        if lines[i].trim_start().starts_with("#[cfg(test)]") {
            break;
        }
        let Some(name) = is_fn(lines[i]) else {
            i += 1;
            continue;
        };
        let (mut depth, mut opened, mut j) = (0i64, false, i);
        while j < lines.len() {
            for c in lines[j].chars() {
                match c {
                    '{' => {
                        depth += 1;
                        opened = true;
                    }
                    '}' => depth -= 1,
                    ';' if !opened && depth == 0 => break, // a declaration without a body
                    _ => {}
                }
            }
            if (opened && depth <= 0) || (!opened && lines[j].trim_end().ends_with(';')) {
                break;
            }
            j += 1;
        }
        if opened {
            out.push((name, i + 1, j - i + 1));
        }
        i += 1;
    }
    out
}

#[test]
fn no_library_function_is_longer_than_the_limit() {
    let mut long = Vec::new();
    let mut seen = 0;
    for files in modules().values() {
        for file in files {
            if file.file_name().is_some_and(|n| n == "tests.rs") || file.components().any(|c| c.as_os_str() == "tests") {
                continue;
            }
            // Brace characters as `char` literals are not braces of the code.
            let text = code(&std::fs::read_to_string(file).unwrap()).replace("'{'", "' '").replace("'}'", "' '");
            for (name, line, n) in function_lengths(&text) {
                seen += 1;
                if n > MAX_FUNCTION_LINES {
                    long.push(format!("{}:{line}: `{name}` is {n} lines", file.display()));
                }
            }
        }
    }
    assert!(seen > 300, "only {seen} functions found: is the scanner broken?");
    assert!(long.is_empty(), "functions over {MAX_FUNCTION_LINES} lines:\n{}", long.join("\n"));
}

#[test]
fn the_function_scanner_counts_bodies_and_skips_declarations() {
    let text = "pub fn a() {\n    let x = 1;\n}\nfn b(x: u32) -> u32;\npub(crate) fn c<T>(\n    t: T,\n) -> T {\n    if true { t } else { t }\n}\n#[cfg(test)]\nfn d() {}\n";
    let got = function_lengths(text);
    assert_eq!(got, vec![("a".to_string(), 1, 3), ("c".to_string(), 5, 5)]);
}

/// The code before a file's inline test module (`#[cfg(test)] mod tests { … }`, which the project
/// keeps at the end); a `#[cfg(test)] mod tests;` declaration is not one.
fn production_part(code: &str) -> &str {
    let inline = |i: &usize| code[i + "#[cfg(test)]".len()..].trim_start().strip_prefix("mod tests").is_some_and(|r| r.trim_start().starts_with('{'));
    code.match_indices("#[cfg(test)]").map(|(i, _)| i).find(inline).map_or(code, |i| &code[..i])
}

#[test]
fn no_unwrap_or_expect_where_input_is_read_or_the_cli_runs() {
    // A bad file must give an error naming it, never a panic: fr-core's `io` (which reads every
    // input) and the `fr` binary's code have no `unwrap()` / `expect(` outside their tests.
    let cli = root().join("../fr-cli/src");
    let mut files = rs_files(&root().join("src/io"));
    files.extend(rs_files(&cli));
    assert!(files.len() > 10, "only {} files found", files.len());
    let mut found = Vec::new();
    for file in files.iter().filter(|f| f.file_name().is_none_or(|n| n != "tests.rs")) {
        let text = code(&std::fs::read_to_string(file).unwrap());
        for (k, line) in production_part(&text).lines().enumerate() {
            if line.contains(".unwrap()") || line.contains(".expect(") {
                found.push(format!("{}:{}: {}", file.display(), k + 1, line.trim()));
            }
        }
    }
    assert!(found.is_empty(), "unwrap/expect in production code:\n{}", found.join("\n"));
}

#[test]
fn the_production_part_stops_at_the_test_module() {
    let text = "fn a() -> u32 { f()? }\n#[cfg(test)]\nmod tests { fn t() { x.unwrap(); } }\n";
    assert_eq!(production_part(text), "fn a() -> u32 { f()? }\n");
    assert!(!production_part(text).contains("unwrap"));
    assert_eq!(production_part("fn b() {}\n"), "fn b() {}\n");
    let declared = "#[cfg(test)]\nmod tests;\nfn c() { y.unwrap(); }\n";
    assert_eq!(production_part(declared), declared, "a declared test file does not end the code");
}
