//! The worker package as the binary embeds it, the digests that name it, and which of its files a
//! worker runs (what a stage's cache key covers).

use std::collections::BTreeSet;

/// What the binary embeds: the pinned requirements and the worker package's files.
///
/// Worker `<name>` is the module `d2rf_workers/<name>.py`, its other modules are
/// `d2rf_workers/<name>_<part>.py`, and `d2rf_workers/common/` is shared by every worker.
#[derive(Clone, Copy)]
pub struct WorkerBundle {
    /// Contents of requirements.txt (exact pins).
    pub requirements: &'static str,
    /// `(path relative to the package root, contents)`, e.g. `("d2rf_workers/flow.py", …)`.
    pub files: &'static [(&'static str, &'static str)],
}

/// The package every worker lives in (`python -m d2rf_workers <name>`).
const PACKAGE: &str = "d2rf_workers";

impl WorkerBundle {
    pub(super) fn requirements_digest(&self) -> String {
        short(blake3::hash(self.requirements.as_bytes()))
    }

    pub(super) fn files_digest(&self) -> String {
        self.digest_of(|_| true)
    }

    /// The digest of the files `keep` selects, over their paths and contents in bundle order (all
    /// of them: [`Self::files_digest`]).
    pub(super) fn digest_of(&self, keep: impl Fn(&str) -> bool) -> String {
        let mut h = blake3::Hasher::new();
        for (path, text) in self.files.iter().filter(|(p, _)| keep(p)) {
            h.update(path.as_bytes());
            h.update(&[0]);
            h.update(text.as_bytes());
            h.update(&[0]);
        }
        short(h.finalize())
    }

    /// The files a run of `workers` executes: the entry point (`__init__.py`, `__main__.py`), each
    /// worker's module and its other modules, the shared `common/` package, and every module of
    /// the package these import (relative or `d2rf_workers.…`, at any depth, the packages' own
    /// `__init__.py` included), transitively. Sorted.
    pub fn worker_files(&self, workers: &[&str]) -> BTreeSet<&'static str> {
        let mut todo: Vec<&'static str> = self
            .files
            .iter()
            .map(|(p, _)| *p)
            .filter(|p| {
                let Some(rel) = p.strip_prefix(PACKAGE).and_then(|r| r.strip_prefix('/')) else { return false };
                rel == "__init__.py"
                    || rel == "__main__.py"
                    || rel.starts_with("common/")
                    || workers.iter().any(|w| rel == format!("{w}.py") || (rel.starts_with(&format!("{w}_")) && !rel.contains('/')))
            })
            .collect();
        let mut out = BTreeSet::new();
        while let Some(path) = todo.pop() {
            if !out.insert(path) {
                continue;
            }
            let text = self.files.iter().find(|(p, _)| *p == path).map_or("", |(_, t)| *t);
            for module in imported_modules(path, text) {
                // A module runs its packages' __init__.py first.
                let parts: Vec<&str> = module.split('.').collect();
                for n in 1..=parts.len() {
                    let base = parts[..n].join("/");
                    let candidates = if n == parts.len() { vec![format!("{base}.py"), format!("{base}/__init__.py")] } else { vec![format!("{base}/__init__.py")] };
                    for c in candidates {
                        if let Some((p, _)) = self.files.iter().find(|(f, _)| *f == c) {
                            todo.push(p);
                        }
                    }
                }
            }
        }
        out
    }
}

/// The package's modules a file imports, as dotted names (`d2rf_workers.common.io`), for both
/// `from X import a, b` (each name may be a module of X too) and `import X`. Other packages' imports
/// come out too and match no file. Lines inside strings are read as code: that can only add files.
fn imported_modules(path: &str, text: &str) -> Vec<String> {
    // The package a relative import starts from: the file's folder.
    let here: Vec<&str> = path.trim_end_matches(".py").split('/').collect();
    let here = &here[..here.len() - 1];
    let mut out = Vec::new();
    let mut lines = text.lines();
    while let Some(line) = lines.next() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix("from ") {
            let Some((from, names)) = rest.split_once(" import ") else { continue };
            let mut names = names.to_string();
            // `from X import (a,\n b)`: the names run on to the closing parenthesis.
            while names.contains('(') && !names.contains(')') {
                match lines.next() {
                    Some(l) => names.push_str(l),
                    None => break,
                }
            }
            let from = from.trim();
            let dots = from.chars().take_while(|&c| c == '.').count();
            let base: Vec<String> = if dots == 0 {
                from.split('.').map(str::to_string).collect()
            } else if dots - 1 <= here.len() {
                let mut b: Vec<String> = here[..here.len() - (dots - 1)].iter().map(|s| s.to_string()).collect();
                b.extend(from[dots..].split('.').filter(|s| !s.is_empty()).map(str::to_string));
                b
            } else {
                continue;
            };
            if base.is_empty() {
                continue;
            }
            let base = base.join(".");
            for name in names.split(',') {
                let name = name.trim_matches(|c: char| c == '(' || c == ')' || c.is_whitespace());
                let name = name.split_whitespace().next().unwrap_or("");
                if !name.is_empty() && name != "*" && name.chars().all(|c| c.is_alphanumeric() || c == '_') {
                    out.push(format!("{base}.{name}"));
                }
            }
            out.push(base);
        } else if let Some(rest) = line.strip_prefix("import ") {
            out.extend(rest.split(',').filter_map(|m| m.split_whitespace().next()).map(str::to_string));
        }
    }
    out.retain(|m| m == PACKAGE || m.starts_with(&format!("{PACKAGE}.")));
    out
}

pub(super) fn short(h: blake3::Hash) -> String {
    h.to_hex()[..16].to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    const FILES: &[(&str, &str)] = &[
        ("d2rf_workers/__init__.py", ""),
        ("d2rf_workers/__main__.py", "import importlib\nfrom .protocol import WorkerError, read_request\n"),
        ("d2rf_workers/bench.py", "from .depth import classical_depth\n"),
        ("d2rf_workers/common/__init__.py", ""),
        ("d2rf_workers/common/io.py", "from ..protocol import log\n"),
        ("d2rf_workers/common/synth.py", "from .io import save_png\n"),
        ("d2rf_workers/depth.py", "from .protocol import log\nfrom .common.io import (load,\n    save)\n"),
        ("d2rf_workers/env.py", "import platform\n"),
        ("d2rf_workers/flow.py", "from .protocol import log\nfrom . import flow_fill\n    from .shared import helper\n"),
        ("d2rf_workers/flow_fill.py", "import numpy as np\n"),
        ("d2rf_workers/flow_unused.py", ""),
        ("d2rf_workers/protocol.py", "import json\n"),
        ("d2rf_workers/shared.py", "import d2rf_workers.tables\n"),
        ("d2rf_workers/tables.py", ""),
    ];

    /// A worker runs the entry point, its own modules, `common/` and what they import from
    /// elsewhere in the package (however deep, however spelt), and no other worker's files.
    #[test]
    fn a_worker_runs_its_modules_common_and_what_they_import() {
        let bundle = WorkerBundle { requirements: "", files: FILES };
        let files = |w: &[&str]| bundle.worker_files(w).into_iter().map(|p| p.trim_start_matches("d2rf_workers/")).collect::<Vec<_>>();
        let base = ["__init__.py", "__main__.py", "common/__init__.py", "common/io.py", "common/synth.py", "protocol.py"];
        let with = |extra: &[&'static str]| {
            let mut v: Vec<&str> = base.iter().chain(extra).copied().collect();
            v.sort();
            v
        };
        assert_eq!(files(&["flow"]), with(&["flow.py", "flow_fill.py", "flow_unused.py", "shared.py", "tables.py"]));
        assert_eq!(files(&["depth"]), with(&["depth.py"]));
        assert_eq!(files(&["bench"]), with(&["bench.py", "depth.py"]), "another worker's module it imports");
        assert_eq!(files(&["depth", "bench"]), with(&["bench.py", "depth.py"]));
    }
}
