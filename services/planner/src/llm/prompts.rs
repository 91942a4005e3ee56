//! The prompts the planner gives a language model, in one place.
//!
//! The embedded model is a base model (not instruction-tuned): it is given few-shot text
//! to continue and candidate continuations to score. The chat backend gets the same
//! content as instructions plus a JSON schema.

use super::Place;

/// Few-shot head for cluster summaries; the model continues `Place:` with a label.
pub const SUMMARY_HEAD: &str = "\
Objects: stove, spatula, cutting board
Place: kitchen counter

Objects: nightstand, blanket, lamp
Place: bedroom nightstand

Objects: couch, coffee table, rug
Place: living room couch

Objects: shower, bath mat, toothbrush
Place: bathroom shower

Objects: monitor, keyboard, office chair
Place: home office desk

Objects: dishwasher, spice rack, oven mitt
Place: kitchen

";

/// The tail of a summary prompt for one cluster.
pub fn summary_tail(members: &[String]) -> String {
    format!("Objects: {}\nPlace:", members.join(", "))
}

/// The two sentences whose continuations score compatibility: where the target is
/// found (continued by a place's summary) and what it stands next to (continued by
/// one of the place's members).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Relation {
    FoundIn,
    NextTo,
}

impl Relation {
    /// The relation's name in cache keys.
    pub fn tag(self) -> &'static str {
        match self {
            Relation::FoundIn => "found-in",
            Relation::NextTo => "next-to",
        }
    }
}

/// The compatibility prompt for `target` under `rel`.
pub fn compatibility_prompt(rel: Relation, target: &str) -> String {
    match rel {
        Relation::FoundIn => format!("In a house, a {target} is most likely found in the"),
        Relation::NextTo => format!("In a house, a {target} is usually found next to the"),
    }
}

/// The chat backend's instruction for a summary.
pub fn summary_chat(members: &[String]) -> String {
    format!(
        "These objects stand together in one part of a house: {}. Name that part of the house \
         in at most four lowercase words (for example \"kitchen counter\", \"bedside\", \"TV corner\"). \
         Answer with JSON {{\"summary\": \"...\"}}.",
        members.join(", ")
    )
}

/// The chat backend's instruction for choosing where an unseen target most likely is.
pub fn choice_chat(target: &str, places: &[Place]) -> String {
    let mut s = format!("A robot in a house looks for a {target} it has not seen yet. Known places, by id:\n");
    for p in places {
        s.push_str(&format!("- id {}: {} ({})\n", p.id, p.summary, p.members.join(", ")));
    }
    s.push_str("Which place is the target most likely near? Answer with JSON {\"id\": <one of the ids above>}.");
    s
}
