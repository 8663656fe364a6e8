//! The worker package as the binary embeds it, and the digests that name it.

/// What the binary embeds: the pinned requirements and the worker package's files.
#[derive(Clone, Copy)]
pub struct WorkerBundle {
    /// Contents of requirements.txt (exact pins).
    pub requirements: &'static str,
    /// `(path relative to the package root, contents)`, e.g. `("d2rf_workers/flow.py", …)`.
    pub files: &'static [(&'static str, &'static str)],
}

impl WorkerBundle {
    pub(super) fn requirements_digest(&self) -> String {
        short(blake3::hash(self.requirements.as_bytes()))
    }

    pub(super) fn files_digest(&self) -> String {
        let mut h = blake3::Hasher::new();
        for (path, text) in self.files {
            h.update(path.as_bytes());
            h.update(&[0]);
            h.update(text.as_bytes());
            h.update(&[0]);
        }
        short(h.finalize())
    }
}

pub(super) fn short(h: blake3::Hash) -> String {
    h.to_hex()[..16].to_string()
}
