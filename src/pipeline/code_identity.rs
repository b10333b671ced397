//! Which source files a pipeline stage's results depend on, derived by following the module graph
//! from the stage's module, so a stage reruns when any of them changes (no hand-kept file lists).
//!
//! Compiled twice: included by build.rs through `#[path]` and as a library module (so tests can
//! run it on an edited copy of the tree). Hence std only, no `crate::` paths, and no file-level
//! `#![allow]`. The scan is a small lexer, not a parser: it errs towards including too much,
//! never too little (an include macro it cannot read is an error, not a silent miss).
use std::collections::{BTreeSet, HashMap, HashSet};
use std::path::Path;
use std::rc::Rc;

/// Files that generated sources under OUT_DIR are made from: (generated file name, sources relative to the manifest dir).
pub type Generated<'a> = &'a [(&'a str, &'a [&'a str])];

/// The files (relative to `manifest`, '/'-separated, sorted) that the module `module` (e.g. "stages::train",
/// relative to the crate root) depends on. `manifest` is the crate directory; the crate root is `manifest/src/lib.rs`.
#[allow(dead_code)] // build.rs uses only some of these
pub fn closure(manifest: &Path, module: &str, generated: Generated) -> Result<BTreeSet<String>, String> {
    let segs: Vec<String> = module.split("::").filter(|s| !s.is_empty() && *s != "crate").map(String::from).collect();
    let mut w = Walk { manifest, generated, parsed: HashMap::new(), files: BTreeSet::new(), queue: Vec::new() };
    let (start, found) = w.node_for(&segs)?;
    if !found {
        let p = segs.join("/");
        return Err(format!("module {module}: neither src/{p}.rs nor src/{p}/mod.rs exists"));
    }
    w.queue.push((start, true));
    let mut done = HashSet::new();
    while let Some((node, children)) = w.queue.pop() {
        if done.insert((node.file.clone(), children)) {
            w.follow(&node, children)?;
        }
    }
    w.files.insert("Cargo.lock".into()); // dependency versions shape results too
    Ok(w.files)
}

/// Feeds each file's relative path and contents to `update`, in order (path bytes, a 0 byte, contents, a 0 byte), so a caller hashes them with any digest.
#[allow(dead_code)]
pub fn digest(manifest: &Path, files: &BTreeSet<String>, update: &mut dyn FnMut(&[u8])) -> Result<(), String> {
    for f in files {
        let bytes = std::fs::read(manifest.join(f)).map_err(|e| format!("reading {f}: {e}"))?;
        update(f.as_bytes());
        update(&[0]);
        update(&bytes);
        update(&[0]);
    }
    Ok(())
}

/// Every module path of the crate whose file lies directly in src/<dir>/ (e.g. dir = "stages": "stages::train" for src/stages/train.rs or src/stages/train/mod.rs; mod.rs of the folder itself excluded), sorted.
#[allow(dead_code)]
pub fn modules_in(manifest: &Path, dir: &str) -> Result<Vec<String>, String> {
    let path = manifest.join("src").join(dir);
    let entries = std::fs::read_dir(&path).map_err(|e| format!("reading {}: {e}", path.display()))?;
    let prefix = dir.trim_matches('/').replace('/', "::");
    let mut out = BTreeSet::new();
    for e in entries {
        let e = e.map_err(|e| format!("reading {}: {e}", path.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let module = match name.strip_suffix(".rs") {
            Some(stem) if stem != "mod" && e.path().is_file() => stem.to_string(),
            None if e.path().join("mod.rs").is_file() => name,
            _ => continue,
        };
        out.insert(format!("{prefix}::{module}"));
    }
    Ok(out.into_iter().collect())
}

/// A module's file (or an include!'d source, which keeps its includer's `module`).
#[derive(Clone)]
struct Node {
    file: String,
    /// Where its child modules' files live: src/a/ for src/a.rs, the file's own folder for mod.rs,
    /// lib.rs and `#[path]` files (rustc treats those like mod.rs).
    dir: String,
    module: Vec<String>,
}

/// What a file's text refers to.
#[derive(Default)]
struct Parsed {
    /// Out-of-line `mod x;`: (enclosing inline modules, x, its `#[path]` if any).
    mods: Vec<(Vec<String>, String, Option<String>)>,
    /// Paths: `None` = from the crate root, `Some(n)` = from the file's module n levels up.
    refs: BTreeSet<(Option<usize>, Vec<String>)>,
    /// (macro, literal path) or (macro, "$VAR/name") for `concat!(env!("VAR"), "/name")`.
    includes: Vec<(String, String)>,
}

struct Walk<'a> {
    manifest: &'a Path,
    generated: Generated<'a>,
    parsed: HashMap<String, Rc<Parsed>>,
    files: BTreeSet<String>,
    queue: Vec<(Node, bool)>,
}

impl Walk<'_> {
    fn root() -> Node {
        Node { file: "src/lib.rs".into(), dir: "src".into(), module: vec![] }
    }

    fn parse(&mut self, file: &str) -> Result<Rc<Parsed>, String> {
        if let Some(p) = self.parsed.get(file) {
            return Ok(p.clone());
        }
        let text = std::fs::read_to_string(self.manifest.join(file)).map_err(|e| format!("reading {file}: {e}"))?;
        let p = Rc::new(scan(&lex(&text)));
        self.parsed.insert(file.into(), p.clone());
        Ok(p)
    }

    fn exists(&self, rel: &str) -> bool {
        self.manifest.join(rel).is_file()
    }

    /// The file of child module `name` of `parent` (inside its inline modules `inline`), if
    /// there is one. A name with no file (an item, an inline module) gives None. Existence
    /// decides, not the `mod` declaration, so modules declared by macros are still found.
    fn child(&mut self, parent: &Node, inline: &[String], name: &str) -> Result<Option<Node>, String> {
        let parsed = self.parse(&parent.file)?;
        let module = [&parent.module[..], inline, &[name.to_string()]].concat();
        let inner = [&[parent.dir.clone()][..], inline].concat().join("/");
        if let Some((_, _, Some(p))) = parsed.mods.iter().find(|(i, n, p)| i == inline && n == name && p.is_some()) {
            // rustc: relative to the file's folder; inside inline modules to `dir`/inline/...
            let base = if inline.is_empty() { parent_dir(&parent.file) } else { inner.clone() };
            let file = normalize(&format!("{base}/{p}"));
            if self.exists(&file) {
                return Ok(Some(Node { dir: parent_dir(&file), file, module }));
            }
        }
        let dir = format!("{inner}/{name}");
        for file in [format!("{dir}.rs"), format!("{dir}/mod.rs")] {
            if self.exists(&file) {
                return Ok(Some(Node { file, dir, module }));
            }
        }
        Ok(None)
    }

    /// The deepest module file on a module path from the crate root (the file holding it when
    /// the path ends in inline modules), and whether that is the module itself.
    fn node_for(&mut self, module: &[String]) -> Result<(Node, bool), String> {
        let mut node = Self::root();
        for seg in module {
            match self.child(&node, &[], seg)? {
                Some(c) => node = c,
                None => return Ok((node, false)),
            }
        }
        Ok((node, true))
    }

    /// Rules 1-5 for one file; `children`: also its declared child modules (never lib.rs's).
    fn follow(&mut self, node: &Node, children: bool) -> Result<(), String> {
        self.files.insert(node.file.clone());
        let parsed = self.parse(&node.file)?;
        if children && !node.module.is_empty() {
            for (inline, name, _) in &parsed.mods {
                if let Some(c) = self.child(node, inline, name)? {
                    self.queue.push((c, true));
                }
            }
        }
        for (up, rest) in &parsed.refs {
            let anchor = match up {
                None => Self::root(),
                Some(n) if *n <= node.module.len() => self.node_for(&node.module[..node.module.len() - n])?.0,
                Some(_) => continue, // more `super`s than levels: not a valid path
            };
            // The deepest module file on the path is a dependency, followed fully. The ones
            // it passes through only declare it: counting them would make every stage stale
            // whenever a sibling module is added to a folder's mod.rs.
            let mut cur = anchor;
            for seg in rest {
                match self.child(&cur, &[], seg)? {
                    Some(c) => cur = c,
                    None => break,
                }
            }
            self.queue.push((cur, true));
        }
        for (mac, arg) in &parsed.includes {
            let gen_name = arg.strip_prefix("$OUT_DIR/");
            if let Some(name) = gen_name.map(|n| n.trim_start_matches('/')) {
                let (_, sources) =
                    self.generated.iter().find(|(g, _)| g.trim_start_matches('/') == name).ok_or_else(|| {
                        format!("{}: {mac}! of OUT_DIR file {name}, which is not among the generated files", node.file)
                    })?;
                self.files.extend(sources.iter().map(|s| s.to_string()));
                continue;
            }
            let file = match arg.strip_prefix("$CARGO_MANIFEST_DIR/") {
                Some(rel) => normalize(rel),
                None if arg.starts_with('$') => {
                    return Err(format!(
                        "{}: {mac}! of something other than a literal path or \
                         concat!(env!(\"OUT_DIR\" or \"CARGO_MANIFEST_DIR\"), \"/name\")",
                        node.file
                    ));
                }
                None => normalize(&format!("{}/{arg}", parent_dir(&node.file))),
            };
            if !self.exists(&file) {
                return Err(format!("{}: {mac}!(\"{arg}\"): {file} does not exist", node.file));
            }
            if mac == "include" {
                // Included source is code of the includer's module: rules 3-5 apply to it.
                self.queue.push((Node { file, dir: node.dir.clone(), module: node.module.clone() }, false));
            } else {
                self.files.insert(file);
            }
        }
        Ok(())
    }
}

fn parent_dir(file: &str) -> String {
    file.rsplit_once('/').map_or(String::new(), |(d, _)| d.to_string())
}

/// Resolves `.` and `..` lexically; a path leaving the manifest dir keeps its leading `..`s.
fn normalize(path: &str) -> String {
    let mut out: Vec<&str> = Vec::new();
    for part in path.split('/') {
        match part {
            "" | "." => {}
            ".." if out.last().is_some_and(|p| *p != "..") => {
                out.pop();
            }
            p => out.push(p),
        }
    }
    out.join("/")
}

#[derive(Clone, PartialEq, Debug)]
enum Tok {
    Ident(String),
    Str(String),
    /// `::`
    Sep,
    Punct(char),
}

/// Tokens of Rust source without comments; string literals keep their raw text (for include
/// macros and `#[path]`), char literals and lifetimes are dropped so they cannot confuse the scan.
fn lex(text: &str) -> Vec<Tok> {
    let c: Vec<char> = text.chars().collect();
    let at = |i: usize| c.get(i).copied().unwrap_or('\0');
    let (mut i, mut out) = (0, Vec::new());
    while i < c.len() {
        let ch = c[i];
        if ch.is_whitespace() {
            i += 1;
        } else if ch == '/' && at(i + 1) == '/' {
            while i < c.len() && c[i] != '\n' {
                i += 1;
            }
        } else if ch == '/' && at(i + 1) == '*' {
            let (mut depth, mut j) = (1, i + 2);
            while j < c.len() && depth > 0 {
                match (c[j], at(j + 1)) {
                    ('/', '*') => (depth, j) = (depth + 1, j + 2),
                    ('*', '/') => (depth, j) = (depth - 1, j + 2),
                    _ => j += 1,
                }
            }
            i = j;
        } else if ch == '"' {
            let mut j = i + 1;
            while j < c.len() && c[j] != '"' {
                j += if c[j] == '\\' { 2 } else { 1 };
            }
            out.push(Tok::Str(c[i + 1..j.min(c.len())].iter().collect()));
            i = j + 1;
        } else if ch == '\'' {
            // 'x' or '\n' is a char literal; otherwise a lifetime or label.
            if at(i + 1) == '\\' {
                let mut j = i + 3; // past the backslash and the escaped char
                while j < c.len() && c[j] != '\'' {
                    j += 1;
                }
                i = j + 1;
            } else if at(i + 2) == '\'' {
                i += 3;
            } else {
                i += 1;
            }
        } else if ch.is_alphanumeric() || ch == '_' {
            let start = i;
            while i < c.len() && (c[i].is_alphanumeric() || c[i] == '_') {
                i += 1;
            }
            let word: String = c[start..i].iter().collect();
            let hashes = c[i..].iter().take_while(|&&h| h == '#').count();
            if matches!(word.as_str(), "r" | "br" | "cr") && at(i + hashes) == '"' {
                let close: Vec<char> = std::iter::once('"').chain(std::iter::repeat_n('#', hashes)).collect();
                let body = i + hashes + 1;
                let end = (body..c.len()).find(|&j| c[j..].starts_with(&close)).unwrap_or(c.len());
                out.push(Tok::Str(c[body..end].iter().collect()));
                i = end + close.len();
            } else if !matches!(word.as_str(), "b" | "c") || !matches!(at(i), '"' | '\'') {
                out.push(Tok::Ident(word)); // else: b"..", c"..", b'x' lex as a plain literal next
            }
        } else if ch == ':' && at(i + 1) == ':' {
            out.push(Tok::Sep);
            i += 2;
        } else {
            out.push(Tok::Punct(ch));
            i += 1;
        }
    }
    out
}

fn ident(t: Option<&Tok>) -> Option<&str> {
    match t {
        Some(Tok::Ident(s)) => Some(s),
        _ => None,
    }
}

/// Finds `mod` declarations, `crate::`/`super::`/`self::` paths and include macros in tokens.
fn scan(t: &[Tok]) -> Parsed {
    let mut p = Parsed::default();
    // Open inline modules as (brace depth outside them, name).
    let (mut depth, mut inline, mut path_attr) = (0usize, Vec::<(usize, String)>::new(), None::<String>);
    let punct = |i: usize, ch: char| t.get(i) == Some(&Tok::Punct(ch));
    let mut i = 0;
    while i < t.len() {
        let word = ident(t.get(i));
        match &t[i] {
            Tok::Punct('{') => depth += 1,
            Tok::Punct('}') => {
                depth = depth.saturating_sub(1);
                if inline.last().is_some_and(|(d, _)| *d == depth) {
                    inline.pop();
                }
            }
            _ => {}
        }
        if matches!(t[i], Tok::Punct(';' | '{' | '}')) {
            path_attr = None;
        }
        if word == Some("path")
            && punct(i + 1, '=')
            && let Some(Tok::Str(s)) = t.get(i + 2)
        {
            path_attr = Some(s.clone()); // `#[path = ".."]`, also inside `cfg_attr`
        }
        if word == Some("mod")
            && let Some(name) = ident(t.get(i + 1))
        {
            if punct(i + 2, ';') {
                let within = inline.iter().map(|(_, n)| n.clone()).collect();
                p.mods.push((within, name.to_string(), path_attr.take()));
            } else if punct(i + 2, '{') {
                inline.push((depth, name.to_string())); // its `{` is counted next
            }
        }
        if let Some(mac @ ("include" | "include_str" | "include_bytes")) = word
            && punct(i + 1, '!')
            && matches!(t.get(i + 2), Some(Tok::Punct('(' | '[' | '{')))
        {
            let arg = match (t.get(i + 3), t.get(i + 9), t.get(i + 12)) {
                (Some(Tok::Str(s)), _, _) => s.clone(),
                (Some(Tok::Ident(c)), Some(Tok::Str(var)), Some(Tok::Str(name)))
                    if c == "concat" && ident(t.get(i + 6)) == Some("env") =>
                {
                    format!("${var}/{}", name.trim_start_matches('/'))
                }
                _ => "$?".into(), // not a form we can read: an error when followed
            };
            p.includes.push((mac.to_string(), arg));
        }
        let starts_path = matches!(word, Some("crate" | "super" | "self"))
            && t.get(i + 1) == Some(&Tok::Sep)
            && (i == 0 || t[i - 1] != Tok::Sep)
            // `pub(in crate::a)` names a visibility, not a dependency
            && !(i >= 2 && ident(t.get(i - 1)) == Some("in") && punct(i - 2, '('));
        if !starts_path {
            i += 1;
            continue;
        }
        let mut ups = None;
        let mut j = i;
        if word != Some("crate") {
            let mut n = 0;
            while let (Some(w @ ("super" | "self")), Some(Tok::Sep)) = (ident(t.get(j)), t.get(j + 1)) {
                n += usize::from(w == "super");
                j += 2;
            }
            // Inside inline modules (`mod tests { use super::*; }`) the first levels stay in this file.
            match n.checked_sub(inline.len()) {
                Some(up) => ups = Some(up),
                None => {
                    i = j;
                    continue;
                }
            }
        } else {
            j += 2;
        }
        let mut paths = Vec::new();
        i = use_tree(t, j, Vec::new(), &mut paths);
        p.refs.extend(paths.into_iter().map(|path| (ups, path)));
    }
    p
}

/// Expands a path or use tree (`a::{b::{c, d}, e}`, `a::*`, `a::b::Item`) into its leaf paths.
fn use_tree(t: &[Tok], mut i: usize, mut path: Vec<String>, out: &mut Vec<Vec<String>>) -> usize {
    loop {
        match t.get(i) {
            Some(Tok::Ident(s)) => {
                if s != "self" {
                    path.push(s.clone());
                }
                i += 1;
                if t.get(i) == Some(&Tok::Sep) {
                    i += 1;
                    continue;
                }
            }
            Some(Tok::Punct('{')) => {
                i += 1;
                while i < t.len() && t[i] != Tok::Punct('}') {
                    i = use_tree(t, i, path.clone(), out);
                    if t.get(i) == Some(&Tok::Punct(',')) {
                        i += 1;
                    } else if t.get(i) != Some(&Tok::Punct('}')) {
                        break; // malformed; stop safely
                    }
                }
                return i + 1;
            }
            Some(Tok::Punct('*')) => i += 1,
            _ => {}
        }
        out.push(path);
        if ident(t.get(i)) == Some("as") {
            i += 2; // `Item as Alias`
        }
        return i;
    }
}

#[cfg(test)]
#[path = "code_identity/tests.rs"]
mod tests;
