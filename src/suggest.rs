//! "Did you mean": the closest valid name to a mistyped preset, stage, param key or ablation.

use d2rf_pipeline::PlanError;

/// Levenshtein distance over characters.
pub fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diag = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let up = row[j + 1];
            row[j + 1] = (up + 1).min(row[j] + 1).min(diag + usize::from(ca != *cb));
            diag = up;
        }
    }
    row[b.len()]
}

/// The candidate nearest to `word`, if it is near enough to be a typo (at most a third of the
/// word's characters changed, and at least 1..=2 allowed).
pub fn closest<'a>(word: &str, candidates: impl IntoIterator<Item = &'a str>) -> Option<&'a str> {
    let limit = (word.chars().count() / 3).max(2);
    candidates.into_iter().map(|c| (edit_distance(word, c), c)).filter(|(d, _)| *d <= limit && *d > 0).min_by_key(|(d, _)| *d).map(|(_, c)| c)
}

/// The nearest valid param key: a typo of the whole key, or the same leaf path under another
/// parent (`train.lens_fit.steps` → `train.kernel.lens_fit.steps`).
fn closest_key<'a>(key: &str, valid: &'a [&'a str]) -> Option<&'a str> {
    if let Some(k) = closest(key, valid.iter().copied()) {
        return Some(k);
    }
    let tail = key.split_once('.').map(|(_, t)| t)?;
    let mut ends: Vec<&str> = valid.iter().copied().filter(|v| v.ends_with(&format!(".{tail}"))).collect();
    ends.sort_by_key(|v| v.len());
    ends.first().copied()
}

fn list(valid: &str) -> Vec<&str> {
    valid.split(", ").map(str::trim).filter(|s| !s.is_empty()).collect()
}

/// The names serde lists in "unknown variant `x`, expected one of `a`, `b`".
pub fn serde_variants(message: &str) -> Option<(String, Vec<String>)> {
    let rest = message.split("unknown variant `").nth(1)?;
    let (word, rest) = rest.split_once('`')?;
    let expected = rest.split("expected ").nth(1)?;
    let names = expected.split('`').skip(1).step_by(2).map(str::to_string).collect::<Vec<_>>();
    Some((word.to_string(), names))
}

/// A one-line hint for an error whose cause is a mistyped name, e.g. "did you mean `fast`?".
pub fn hint(e: &anyhow::Error) -> Option<String> {
    let found = |word: &str, candidates: Vec<&str>| closest(word, candidates).map(|c| format!("did you mean `{c}`?"));
    for cause in e.chain() {
        if let Some(p) = cause.downcast_ref::<PlanError>() {
            return match p {
                PlanError::UnknownPreset { name, valid } => found(name, list(valid)),
                PlanError::UnknownStage { key, stage, valid } => {
                    let c = closest(stage, list(valid))?;
                    Some(format!("did you mean `{}`?", key.replacen(stage.as_str(), c, 1)))
                }
                PlanError::UnknownKey { key, valid, .. } => closest_key(key, &list(valid)).map(|c| format!("did you mean `{c}`?")),
                // A stage refusing a value: serde's "unknown variant" names the valid ones.
                other => serde_variants(&other.to_string()).and_then(|(w, names)| found(&w, names.iter().map(String::as_str).collect())),
            };
        }
        if let Some(d2rf_pipeline::runner::GraphError::UnknownStage { name, valid }) = cause.downcast_ref::<d2rf_pipeline::runner::GraphError>() {
            return found(name, list(valid));
        }
        if let Some((word, names)) = serde_variants(&cause.to_string()) {
            return found(&word, names.iter().map(String::as_str).collect());
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn distances_count_single_character_edits() {
        assert_eq!(edit_distance("kitten", "sitting"), 3);
        assert_eq!(edit_distance("", "abc"), 3);
        assert_eq!(edit_distance("flow", "flow"), 0);
    }

    #[test]
    fn typos_find_their_name_and_strangers_find_none() {
        assert_eq!(closest("fsat", ["fast", "smoke", "paper", "preview"]), Some("fast"));
        assert_eq!(closest("previw", ["fast", "smoke", "paper", "preview"]), Some("preview"));
        assert_eq!(closest("turbo", ["fast", "smoke", "paper"]), None);
        let keys = ["train.iterations", "train.kernel.lens_fit.steps", "train.seed"];
        assert_eq!(closest_key("train.iteratons", &keys), Some("train.iterations"));
        assert_eq!(closest_key("train.lens_fit.steps", &keys), Some("train.kernel.lens_fit.steps"));
    }

    #[test]
    fn serde_unknown_variant_messages_are_read() {
        let (w, names) = serde_variants("unknown variant `no-defocs`, expected one of `full`, `no-defocus`").unwrap();
        assert_eq!((w.as_str(), names), ("no-defocs", vec!["full".to_string(), "no-defocus".to_string()]));
    }
}
