//! A stage's cache key from its ingredients, and its freshness: fresh, stale (and why) or missing.

use std::collections::BTreeMap;
use std::path::PathBuf;

use super::{Decision, Outcome, RunRequest, Runner, StageReport};
use crate::cache::{read_manifest, verify, KeyInputs, Manifest};
use crate::freshness::{explain, Freshness, StaleReason};
use crate::plan::Plan;
use crate::stage::Stage;

impl Runner<'_> {
    /// The directory and manifest of `stage`'s current artifact.
    pub(super) fn current_manifest(&self, stage: &str) -> Option<(PathBuf, Manifest)> {
        let dir = self.workspace.artifact_dir(&self.workspace.pointer(stage)?);
        let m = read_manifest(&dir).ok().flatten()?;
        Some((dir, m))
    }

    pub(super) fn not_requested(&self, s: &dyn Stage) -> StageReport {
        let (key, artifact) = match self.workspace.pointer(s.name()) {
            Some(p) => (Some(p.key.clone()), Some(self.workspace.artifact_dir(&p))),
            None => (None, None),
        };
        let freshness = if key.is_some() { Freshness::Unchecked } else { Freshness::Missing };
        StageReport { stage: s.name().to_string(), freshness, outcome: Outcome::NotRequested, key, artifact }
    }

    /// Freshness of a stage whose input `pending` is not settled yet.
    pub(super) fn pending_freshness(&self, s: &dyn Stage, pending: &str) -> Freshness {
        match self.workspace.pointer(s.name()) {
            Some(_) => Freshness::Stale(StaleReason::InputPending { inputs: vec![pending.to_string()] }),
            None => Freshness::Missing,
        }
    }

    fn key_inputs(&self, s: &dyn Stage, plan: &Plan, digests: &BTreeMap<String, String>) -> Result<KeyInputs, String> {
        let mut files = BTreeMap::new();
        for (name, path) in declared_files(s, plan) {
            let d = self.workspace.file_digest(&path).map_err(|e| e.to_string())?;
            files.insert(name, d);
        }
        Ok(KeyInputs {
            stage: s.name().to_string(),
            version: s.version(),
            params: plan.stage_params(s.name()),
            inputs: s.inputs().iter().map(|i| (i.to_string(), digests[*i].clone())).collect(),
            files,
            python: s.uses_python().then(|| self.python.fingerprint(s.python_workers())),
        })
    }

    pub(super) fn decide(&self, s: &dyn Stage, plan: &Plan, digests: &BTreeMap<String, String>, req: &RunRequest) -> Decision {
        let key_inputs = match self.key_inputs(s, plan, digests) {
            Ok(k) => k,
            Err(e) => {
                let freshness = if self.workspace.pointer(s.name()).is_some() { Freshness::Stale(StaleReason::FileChanged { files: vec![] }) } else { Freshness::Missing };
                return Decision::Blocked(Outcome::Failed { error: e }, freshness);
            }
        };
        let key = key_inputs.key();
        let mut existing = self.workspace.store.lookup(s.name(), s.version(), &key);
        let dir = self.workspace.store.artifact_dir(s.name(), s.version(), &key);
        let damage = existing.as_ref().and_then(|m| verify(&dir, m, req.verify).err());
        if damage.is_some() {
            existing = None; // reported and rebuilt, never used
        }
        let freshness = if let Some(d) = damage {
            Freshness::Stale(StaleReason::Damaged { problem: d.to_string() })
        } else if req.force.contains(s.name()) {
            Freshness::Stale(StaleReason::Forced)
        } else if existing.is_some() {
            Freshness::Fresh
        } else {
            self.explain_against_current(s.name(), &key_inputs)
        };
        Decision::Ready { freshness, key_inputs, key, existing }
    }

    fn explain_against_current(&self, stage: &str, new: &KeyInputs) -> Freshness {
        let Some(p) = self.workspace.pointer(stage) else { return Freshness::Missing };
        match read_manifest(&self.workspace.artifact_dir(&p)) {
            Ok(Some(old)) => Freshness::Stale(match explain(&old.key_inputs, new) {
                Some(StaleReason::InputChanged { inputs, .. }) => {
                    let details = inputs.iter().filter_map(|i| self.describe_input_change(i, old.key_inputs.inputs.get(i)?)).collect();
                    StaleReason::InputChanged { inputs, details }
                }
                reason => reason.unwrap_or(StaleReason::ArtifactGone),
            }),
            _ => Freshness::Stale(StaleReason::ArtifactGone),
        }
    }

    /// Upstream stage `input`'s words for how its current artifact differs from the one of
    /// content `old_digest` (found among its cached artifacts) that a stale stage was built from.
    fn describe_input_change(&self, input: &str, old_digest: &str) -> Option<String> {
        let stage = self.graph.get(input).ok()?;
        let new = self.workspace.artifact_dir(&self.workspace.pointer(input)?);
        let versions = self.workspace.store.cache_root.join(format!("{input}-v{}", stage.version()));
        let old = std::fs::read_dir(versions).ok()?.filter_map(Result::ok).map(|e| e.path()).find(|d| {
            read_manifest(d).ok().flatten().is_some_and(|m| m.content_digest == old_digest)
        })?;
        stage.describe_change(&old, &new)
    }
}

pub(super) fn declared_files(s: &dyn Stage, plan: &Plan) -> BTreeMap<String, PathBuf> {
    s.file_inputs().iter().filter_map(|f| plan.files.get(*f).map(|p| (f.to_string(), p.clone()))).collect()
}
