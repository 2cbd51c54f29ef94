//! The layout's rules, checked on the source text (`cargo test --test architecture`):
//!
//! 1. The file-level import graph of `src/` has no cycle. Every file is a node; a file
//!    depends on another when its code (not its comments, not its `#[cfg(test)] mod
//!    tests`) names a path inside it: `crate::a::b::…`, `super::…`, `self::…`, or a child
//!    module by its bare name. `pub mod x;` declarations are not dependencies. So a
//!    `mod.rs` that re-exports from a child and a child that imports from its `mod.rs`
//!    form a cycle, as do two sibling modules that import each other.
//! 2. clap and anyhow appear only in `src/cli/` and `src/main.rs` (STYLE.md: typed errors
//!    in the library, the command line in one place).
//! 3. The pure modules (estimator, sensors, sim, GP math, eval metrics, config
//!    validation) use no tokio, read no clock and do no file I/O; the few files allowed
//!    file I/O are listed with the reason.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// One source file: its module path (`["estimator", "pipeline"]`) and its code.
struct SourceFile {
    rel: String,
    module: Vec<String>,
    code: String,
}

fn collect(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).expect("read src/") {
        let p = e.expect("dir entry").path();
        if p.is_dir() {
            collect(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// The module path of a file under `src/` (`src/gp/mod.rs` → `["gp"]`).
fn module_of(rel: &Path) -> Vec<String> {
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().into_owned())
        .collect();
    let last = parts.pop().expect("file name");
    match last.as_str() {
        "mod.rs" | "lib.rs" | "main.rs" => {}
        f => parts.push(f.trim_end_matches(".rs").to_string()),
    }
    parts
}

/// The code of a file without comments and without its unit-test module.
fn code_of(text: &str) -> String {
    let mut code = String::new();
    let lines: Vec<&str> = text.lines().collect();
    for (i, line) in lines.iter().enumerate() {
        let t = line.trim_start();
        if t.starts_with("#[cfg(test)]")
            && lines
                .get(i + 1)
                .is_some_and(|n| n.trim_start().starts_with("mod tests"))
        {
            break;
        }
        if t.starts_with("//") {
            continue;
        }
        // Trailing comments (a `//` outside a string is rare enough in this code base
        // that cutting at the first one after code is good enough for path scanning).
        let line = match line.find(" // ") {
            Some(k) if !line[..k].contains('"') => &line[..k],
            _ => line,
        };
        code.push_str(line);
        code.push('\n');
    }
    code
}

fn sources() -> Vec<SourceFile> {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    collect(&src, &mut files);
    files.sort();
    files
        .into_iter()
        .map(|p| {
            let rel = p.strip_prefix(&src).expect("under src").to_path_buf();
            let text = std::fs::read_to_string(&p).expect("read source");
            SourceFile {
                rel: format!("src/{}", rel.display()),
                module: module_of(&rel),
                code: code_of(&text),
            }
        })
        .collect()
}

/// Expands a `use` tree (`a::{b, c::{d, e}}`) into its paths.
fn expand_use(tree: &str) -> Vec<String> {
    let tree = tree.trim();
    let Some(open) = tree.find('{') else {
        return vec![tree.split(" as ").next().unwrap_or(tree).trim().to_string()];
    };
    let prefix = &tree[..open];
    let inner = &tree[open + 1..tree.rfind('}').unwrap_or(tree.len())];
    let mut parts = Vec::new();
    let (mut depth, mut start) = (0usize, 0usize);
    for (i, ch) in inner.char_indices() {
        match ch {
            '{' => depth += 1,
            '}' => depth -= 1,
            ',' if depth == 0 => {
                parts.push(&inner[start..i]);
                start = i + 1;
            }
            _ => {}
        }
    }
    parts.push(&inner[start..]);
    parts
        .into_iter()
        .filter(|p| !p.trim().is_empty())
        .flat_map(expand_use)
        .map(|p| {
            if p == "self" {
                prefix.trim_end_matches("::").to_string()
            } else {
                format!("{prefix}{p}")
            }
        })
        .collect()
}

/// Every path the code names: expanded `use` trees and inline `a::b::c` paths.
fn paths_in(code: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = code;
    while let Some(k) = rest.find("use ") {
        let before = rest[..k].chars().last();
        let after = &rest[k + 4..];
        if before.is_none_or(|c| !(c.is_alphanumeric() || c == '_')) {
            if let Some(end) = after.find(';') {
                out.extend(expand_use(&after[..end]));
            }
        }
        rest = after;
    }
    // Inline paths: maximal runs of `ident::ident::…` not preceded by `::`.
    let bytes = code.as_bytes();
    let is_ident = |b: u8| b.is_ascii_alphanumeric() || b == b'_';
    let mut i = 0;
    while i < bytes.len() {
        if is_ident(bytes[i]) && (i == 0 || !is_ident(bytes[i - 1])) {
            let preceded = i >= 2 && &bytes[i - 2..i] == b"::";
            let mut j = i;
            loop {
                while j < bytes.len() && is_ident(bytes[j]) {
                    j += 1;
                }
                if j + 2 < bytes.len() && &bytes[j..j + 2] == b"::" && is_ident(bytes[j + 2]) {
                    j += 2;
                } else {
                    break;
                }
            }
            let path = &code[i..j];
            if !preceded && path.contains("::") {
                out.push(path.to_string());
            }
            i = j.max(i + 1);
        } else {
            i += 1;
        }
    }
    out
}

/// The file a path resolves into, seen from module `from` (longest module prefix).
fn resolve(
    path: &str,
    from: &[String],
    from_is_dir_module: bool,
    modules: &BTreeMap<Vec<String>, usize>,
) -> Option<usize> {
    let segs: Vec<&str> = path.split("::").map(str::trim).collect();
    let mut base: Vec<String> = match segs[0] {
        "crate" => Vec::new(),
        "self" => from.to_vec(),
        "super" => {
            let mut b = from.to_vec();
            b.pop();
            b
        }
        _ => {
            // A bare child module name (`sensors::Sensors` inside `sim`).
            let mut b = from.to_vec();
            if !from_is_dir_module {
                return None;
            }
            b.push(segs[0].to_string());
            if !modules.contains_key(&b) {
                return None;
            }
            b.pop();
            b
        }
    };
    let mut rest = match segs[0] {
        "crate" | "self" | "super" => &segs[1..],
        _ => &segs[..],
    };
    while rest.first() == Some(&"super") {
        base.pop();
        rest = &rest[1..];
    }
    let mut best = modules.get(&base).copied();
    for s in rest {
        base.push(s.to_string());
        match modules.get(&base) {
            Some(&f) => best = Some(f),
            None => break,
        }
    }
    best
}

fn graph(files: &[SourceFile]) -> Vec<BTreeSet<usize>> {
    let lib: Vec<usize> = (0..files.len())
        .filter(|&i| files[i].rel != "src/main.rs")
        .collect();
    let modules: BTreeMap<Vec<String>, usize> =
        lib.iter().map(|&i| (files[i].module.clone(), i)).collect();
    let mut edges = vec![BTreeSet::new(); files.len()];
    for &i in &lib {
        let f = &files[i];
        let dir_module = f.rel.ends_with("mod.rs") || f.rel.ends_with("lib.rs");
        for p in paths_in(&f.code) {
            if let Some(j) = resolve(&p, &f.module, dir_module, &modules) {
                if j != i {
                    edges[i].insert(j);
                }
            }
        }
    }
    edges
}

/// A cycle of the graph, if any, as file names.
fn find_cycle(files: &[SourceFile], edges: &[BTreeSet<usize>]) -> Option<Vec<String>> {
    // 0 = unvisited, 1 = on the stack, 2 = done.
    fn dfs(v: usize, e: &[BTreeSet<usize>], st: &mut [u8], stack: &mut Vec<usize>) -> bool {
        st[v] = 1;
        stack.push(v);
        for &w in &e[v] {
            if st[w] == 1 {
                stack.push(w);
                return true;
            }
            if st[w] == 0 && dfs(w, e, st, stack) {
                return true;
            }
        }
        stack.pop();
        st[v] = 2;
        false
    }
    let mut st = vec![0u8; files.len()];
    for v in 0..files.len() {
        let mut stack = Vec::new();
        if st[v] == 0 && dfs(v, edges, &mut st, &mut stack) {
            let last = *stack.last().expect("cycle end");
            let first = stack.iter().position(|&x| x == last).expect("cycle start");
            return Some(
                stack[first..]
                    .iter()
                    .map(|&i| files[i].rel.clone())
                    .collect(),
            );
        }
    }
    None
}

#[test]
fn the_module_graph_has_no_cycle() {
    let files = sources();
    let edges = graph(&files);
    let n_edges: usize = edges.iter().map(BTreeSet::len).sum();
    assert!(
        files.len() > 30 && n_edges > 40,
        "the scan found too little to be meaningful: {} files, {n_edges} edges",
        files.len()
    );
    if let Some(c) = find_cycle(&files, &edges) {
        // Every edge on some cycle, so one run shows all there is to untangle.
        let reaches = |from: usize, to: usize| {
            let (mut seen, mut todo) = (vec![false; files.len()], vec![from]);
            while let Some(v) = todo.pop() {
                if v == to {
                    return true;
                }
                if !std::mem::replace(&mut seen[v], true) {
                    todo.extend(edges[v].iter().copied());
                }
            }
            false
        };
        let on_cycles: Vec<String> = (0..files.len())
            .flat_map(|a| edges[a].iter().map(move |&b| (a, b)))
            .filter(|&(a, b)| reaches(b, a))
            .map(|(a, b)| format!("  {} → {}", files[a].rel, files[b].rel))
            .collect();
        panic!(
            "import cycle: {}\nedges on cycles:\n{}",
            c.join(" → "),
            on_cycles.join("\n")
        );
    }
}

#[test]
fn the_cycle_finder_finds_a_planted_cycle() {
    // The checker itself must be able to fail: a mod.rs that re-exports from its child and
    // a child that imports from its parent.
    let files = vec![
        SourceFile {
            rel: "src/lib.rs".into(),
            module: vec![],
            code: "pub mod a;\n".into(),
        },
        SourceFile {
            rel: "src/a/mod.rs".into(),
            module: vec!["a".into()],
            code: code_of("pub mod b;\npub use b::{Thing, Other as O};\n// use crate::x;\n"),
        },
        SourceFile {
            rel: "src/a/b.rs".into(),
            module: vec!["a".into(), "b".into()],
            code: code_of("fn f() { let _ = super::Helper::new(); }\n#[cfg(test)]\nmod tests {\n    use crate::a::b::*;\n}\n"),
        },
    ];
    let edges = graph(&files);
    assert_eq!(edges[1], BTreeSet::from([2]));
    assert_eq!(edges[2], BTreeSet::from([1]));
    let c = find_cycle(&files, &edges).expect("the planted cycle");
    assert!(c.contains(&"src/a/b.rs".to_string()), "{c:?}");
}

/// Files whose code names `word` as a path segment or crate (`anyhow::`, `clap::`, `tokio`).
fn files_naming(files: &[SourceFile], word: &str) -> Vec<String> {
    files
        .iter()
        .filter(|f| {
            paths_in(&f.code)
                .iter()
                .any(|p| p.split("::").any(|s| s.trim() == word))
                || f.code.contains(&format!("{word}::"))
        })
        .map(|f| f.rel.clone())
        .collect()
}

#[test]
fn clap_and_anyhow_only_in_the_command_line() {
    let files = sources();
    for word in ["clap", "anyhow"] {
        let outside: Vec<String> = files_naming(&files, word)
            .into_iter()
            .filter(|f| !(f.starts_with("src/cli/") || f == "src/main.rs"))
            .collect();
        assert!(
            outside.is_empty(),
            "{word} used outside src/cli/ and src/main.rs: {outside:?}"
        );
    }
}

/// Whether `code` names `word` as a whole identifier (`File::` but not `ModelFile::`).
fn names(code: &str, word: &str) -> bool {
    code.match_indices(word).any(|(k, _)| {
        code[..k]
            .chars()
            .last()
            .is_none_or(|c| !(c.is_alphanumeric() || c == '_'))
    })
}

/// Files of the pure layer that may touch the filesystem, and why.
const FILE_IO_ALLOWED: &[(&str, &str)] = &[
    (
        "src/config/mod.rs",
        "Config::load reads the file, then parses text",
    ),
    (
        "src/config/daemon.rs",
        "reads the signing key named by `mavlink.signing_key_file`, so a bad key is a config error at start",
    ),
    ("src/gp/load.rs", "reads the model file"),
    ("src/eval/report.rs", "writes the SVG figures it draws"),
];

#[test]
fn pure_modules_use_no_tokio_no_clock_no_files() {
    let files = sources();
    let pure = |rel: &str| {
        [
            "src/estimator/",
            "src/sensors/",
            "src/sim/",
            "src/gp/",
            "src/eval/",
            "src/config/",
            "src/daemon/pilot.rs",
        ]
        .iter()
        .any(|p| rel.starts_with(p))
    };
    let mut bad = Vec::new();
    for f in files.iter().filter(|f| pure(&f.rel)) {
        for (needle, what) in [
            ("tokio", "tokio"),
            ("Instant::now", "the clock"),
            ("SystemTime", "the clock"),
            ("std::thread::sleep", "sleeps"),
        ] {
            if f.code.contains(needle) {
                bad.push(format!("{} uses {what} ({needle})", f.rel));
            }
        }
        let io_ok = FILE_IO_ALLOWED.iter().any(|(r, _)| *r == f.rel);
        let fs = paths_in(&f.code).iter().any(|p| p.starts_with("std::fs"));
        if !io_ok && (fs || names(&f.code, "File::") || names(&f.code, "OpenOptions")) {
            bad.push(format!("{} does file I/O", f.rel));
        }
    }
    assert!(
        bad.is_empty(),
        "pure modules break the rules:\n{}",
        bad.join("\n")
    );
}
