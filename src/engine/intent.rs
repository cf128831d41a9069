//! Intent queries: a client that knows its goal conditions the answer on an action, an
//! object or free text ("where would I pour?"). This module checks an [`Intent`] against
//! the model (labels, pairs, text limits; before any queue slot is taken) and ranks the
//! candidate (action, object) pairs of one image under it.

use crate::error::{Result, SeaError};
use crate::model::manifest::Label;
use crate::model::{ModelSpec, Scores};

/// How candidate pairs are ranked.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Ranking {
    /// p(action)·p(object) over the bundle's valid pairs, renormalised (the default).
    #[default]
    Joint,
    /// The paper's inference: each head on its own, composed into a caption even when
    /// the bundle does not list the pair (`known_pair: false`).
    Heads,
}

impl std::str::FromStr for Ranking {
    type Err = SeaError;

    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "" | "joint" => Ok(Ranking::Joint),
            "heads" => Ok(Ranking::Heads),
            other => Err(SeaError::BadOptions(format!(
                "ranking {other:?}: expected joint or heads"
            ))),
        }
    }
}

/// What the client asks about (the same fields on every transport).
#[derive(Debug, Clone, Default)]
pub struct Intent {
    /// Only pairs with this action (label `cut_with` or phrase `cut with`).
    pub action: Option<String>,
    /// Only pairs with this object.
    pub object: Option<String>,
    /// Free text to locate (`query.heatmap`) and match to known captions (`query.nearest`).
    pub text: Option<String>,
    pub ranking: Ranking,
}

/// A free-text query, tokenized.
#[derive(Debug, Clone)]
pub struct TextQuery {
    pub text: String,
    pub ids: Vec<i64>,
}

/// An intent checked against the model.
#[derive(Debug, Clone, Default)]
pub struct Resolved {
    pub action: Option<usize>,
    pub object: Option<usize>,
    pub text: Option<TextQuery>,
    pub ranking: Ranking,
}

/// One ranked (action, object) candidate.
#[derive(Debug, Clone, Copy)]
pub struct Candidate {
    pub action: usize,
    pub object: usize,
    /// Index in [`ModelSpec::pairs`]; `None` for a pair the bundle does not list.
    pub pair: Option<usize>,
    pub score: f64,
}

/// Checks `intent` against `spec`: labels exist, a joint-ranked action + object is a
/// valid pair, text is non-empty, within `max_text_bytes` and in the vocabulary.
pub fn resolve(spec: &ModelSpec, intent: &Intent, max_text_bytes: usize) -> Result<Resolved> {
    let m = &spec.manifest;
    let action = intent
        .action
        .as_deref()
        .map(|a| label_index(&m.actions, a, "action"))
        .transpose()?;
    let object = intent
        .object
        .as_deref()
        .map(|o| label_index(&m.objects, o, "object"))
        .transpose()?;
    if let (Some(a), Some(o), Ranking::Joint) = (action, object, intent.ranking)
        && spec.pair_index(a, o).is_none()
    {
        let with: Vec<&str> = spec
            .pairs
            .iter()
            .filter(|p| p.action == a)
            .map(|p| m.objects[p.object].label.as_str())
            .collect();
        return Err(SeaError::UnknownPair(format!(
            "the model does not know the pair ({}, {}); objects valid with {}: {} (ranking=heads scores any pair)",
            m.actions[a].label,
            m.objects[o].label,
            m.actions[a].label,
            with.join(", ")
        )));
    }
    if intent.ranking == Ranking::Joint && (action.is_some() || object.is_some()) {
        let any = spec
            .pairs
            .iter()
            .any(|p| action.is_none_or(|a| a == p.action) && object.is_none_or(|o| o == p.object));
        if !any {
            let named = [
                action.map(|a| format!("action {}", m.actions[a].label)),
                object.map(|o| format!("object {}", m.objects[o].label)),
            ];
            return Err(SeaError::UnknownPair(format!(
                "no pair the model lists has {}",
                named
                    .into_iter()
                    .flatten()
                    .collect::<Vec<_>>()
                    .join(" and ")
            )));
        }
    }
    let text = intent
        .text
        .as_deref()
        .map(|t| text_query(spec, t, max_text_bytes))
        .transpose()?;
    Ok(Resolved {
        action,
        object,
        text,
        ranking: intent.ranking,
    })
}

/// The index of `given` in `labels`: its label, or its display phrase (`cut with`).
fn label_index(labels: &[Label], given: &str, kind: &str) -> Result<usize> {
    let g = given.trim().to_lowercase();
    if let Some(i) = labels
        .iter()
        .position(|l| l.label == g || l.phrase == g || l.label == g.replace(' ', "_"))
    {
        return Ok(i);
    }
    let mut by_distance: Vec<(usize, &str)> = labels
        .iter()
        .map(|l| (strsim::levenshtein(&g, &l.label), l.label.as_str()))
        .collect();
    by_distance.sort();
    let closest: Vec<&str> = by_distance.iter().take(3).map(|(_, l)| *l).collect();
    let all: Vec<&str> = labels.iter().map(|l| l.label.as_str()).collect();
    Err(SeaError::UnknownLabel(format!(
        "unknown {kind} {given:?}; closest: {}; valid: {}",
        closest.join(", "),
        all.join(", ")
    )))
}

/// Checks and tokenizes a free-text query.
fn text_query(spec: &ModelSpec, text: &str, max_bytes: usize) -> Result<TextQuery> {
    let text = text.trim();
    if text.is_empty() {
        return Err(SeaError::BadText("text is empty".into()));
    }
    if text.len() > max_bytes {
        return Err(SeaError::BadText(format!(
            "text is {} bytes, over the limit of {max_bytes} (--max-text-bytes)",
            text.len()
        )));
    }
    if !spec.has_text_encoder {
        return Err(SeaError::NoTextEncoder(format!(
            "model {:?} ships no text encoder (files.text), so it cannot encode free text; action and object queries still work",
            spec.manifest.name
        )));
    }
    let (ids, unknown) = spec.tokenizer.encode(text)?;
    if !unknown.is_empty() {
        let quoted: Vec<String> = unknown.iter().map(|w| format!("{w:?}")).collect();
        return Err(SeaError::UnknownWords(format!(
            "the tokenizer of {:?} does not know {}: its vocabulary is only the words of its captions",
            spec.manifest.name,
            quoted.join(", ")
        )));
    }
    Ok(TextQuery {
        text: text.to_string(),
        ids,
    })
}

/// The candidates of one image under `q`, best first, at most `k`.
pub fn rank(spec: &ModelSpec, scores: &Scores, q: &Resolved, k: usize) -> Vec<Candidate> {
    let wanted =
        |a: usize, o: usize| q.action.is_none_or(|x| x == a) && q.object.is_none_or(|x| x == o);
    let mut out: Vec<Candidate> = match q.ranking {
        Ranking::Joint => spec
            .pairs
            .iter()
            .enumerate()
            .filter(|(_, p)| wanted(p.action, p.object))
            .map(|(i, p)| Candidate {
                action: p.action,
                object: p.object,
                pair: Some(i),
                score: scores.pairs[i],
            })
            .collect(),
        Ranking::Heads => {
            let (na, no) = (scores.action.len(), scores.object.len());
            (0..na)
                .flat_map(|a| (0..no).map(move |o| (a, o)))
                .filter(|&(a, o)| wanted(a, o))
                .map(|(a, o)| Candidate {
                    action: a,
                    object: o,
                    pair: spec.pair_index(a, o),
                    score: scores.action[a] * scores.object[o],
                })
                .collect()
        }
    };
    // Stable: ties keep vocabulary / pair order, as the unconditioned ranking does.
    out.sort_by(|x, y| y.score.total_cmp(&x.score));
    out.truncate(k);
    out
}

/// Known captions nearest to a unit text embedding, by cosine: (pair index, similarity).
pub fn nearest(spec: &ModelSpec, text: &[f32], n: usize) -> Vec<(usize, f32)> {
    let mut sims: Vec<(usize, f32)> = spec
        .pairs
        .iter()
        .enumerate()
        .map(|(i, p)| (i, p.text_embed.iter().zip(text).map(|(a, b)| a * b).sum()))
        .collect();
    sims.sort_by(|x, y| y.1.total_cmp(&x.1));
    sims.truncate(n);
    sims
}
