//! The stage graph: unique names, inputs that exist, no cycles; stages in an order where each
//! follows its inputs.

use std::collections::BTreeSet;

use crate::stage::Stage;


/// The stages of a pipeline, checked once: unique names, inputs that exist, no cycles.
pub struct Graph {
    stages: Vec<Box<dyn Stage>>,
}

#[derive(Debug, thiserror::Error)]
pub enum GraphError {
    #[error("unknown stage '{name}'; stages: {valid}")]
    UnknownStage { name: String, valid: String },
    #[error("invalid stage graph: {0}")]
    Invalid(String),
}

impl Graph {
    /// `stages` in any order; they are sorted so that every stage follows its inputs.
    pub fn new(stages: Vec<Box<dyn Stage>>) -> Result<Self, GraphError> {
        let names: BTreeSet<&str> = stages.iter().map(|s| s.name()).collect();
        if names.len() != stages.len() {
            return Err(GraphError::Invalid("two stages share a name".into()));
        }
        for s in &stages {
            for i in s.inputs() {
                if !names.contains(i) {
                    return Err(GraphError::Invalid(format!("stage {} needs unknown stage {i}", s.name())));
                }
            }
        }
        let mut pending = stages;
        let mut sorted: Vec<Box<dyn Stage>> = Vec::new();
        while !pending.is_empty() {
            let done: BTreeSet<&str> = sorted.iter().map(|s| s.name()).collect();
            let Some(pos) = pending.iter().position(|s| s.inputs().iter().all(|i| done.contains(i))) else {
                return Err(GraphError::Invalid("the stages' inputs form a cycle".into()));
            };
            sorted.push(pending.remove(pos));
        }
        Ok(Graph { stages: sorted })
    }

    /// In graph order.
    pub fn stages(&self) -> impl Iterator<Item = &dyn Stage> {
        self.stages.iter().map(|s| s.as_ref())
    }

    pub fn get(&self, name: &str) -> Result<&dyn Stage, GraphError> {
        self.stages().find(|s| s.name() == name).ok_or_else(|| GraphError::UnknownStage {
            name: name.to_string(),
            valid: self.stages().map(|s| s.name()).collect::<Vec<_>>().join(", "),
        })
    }

    /// `name` and everything it needs, transitively.
    pub fn ancestors_and_self(&self, name: &str) -> Result<BTreeSet<String>, GraphError> {
        let mut out = BTreeSet::new();
        let mut todo = vec![name.to_string()];
        while let Some(n) = todo.pop() {
            let s = self.get(&n)?;
            if out.insert(n) {
                todo.extend(s.inputs().iter().map(|i| i.to_string()));
            }
        }
        Ok(out)
    }

    /// Stages that need `name`, transitively.
    pub fn dependants(&self, name: &str) -> BTreeSet<String> {
        let mut out = BTreeSet::new();
        for s in self.stages() {
            if s.inputs().iter().any(|i| *i == name || out.contains(*i)) {
                out.insert(s.name().to_string());
            }
        }
        out
    }
}
