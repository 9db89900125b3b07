//! `g_parse`: project a free-form description onto the canonical [`Slots`].
//!
//! # Procedure (both modes; the paper's appendix "Parser Definition")
//! 1. **Preprocess**: strip XML/HTML tags (`<success>`, `</s>`, ...), lowercase.
//! 2. **Split sentences** on `.` `;` `!` `?`.
//! 3. **Tokenize** each sentence into words: hyphens between letters split words (so
//!    "end-effector" reads as "end effector" and "left-hand" as "left hand"), a possessive `'s` is
//!    dropped, `n't` becomes `not`, a signed axis (`-x`, `+z`) is one token, a comma is a token.
//! 4. **Attribute** the sentence to the robot and/or the object by aliases ([`ROBOT_ALIASES`],
//!    [`OBJECT_ALIASES`], plurals accepted). Robot only: all cues go to the robot; object only:
//!    all to the object; both: the sentence is split at the object noun (see the modes below).
//! 5. **Match cue patterns** (ordered phrase rules; a token used by one rule is not reused by a
//!    later one) that yield claims: axis directions, gripper, approach, target progress,
//!    stationarity.
//! 6. **Resolve**: the claims of each slot are pooled over the whole description (this is the
//!    same as running the patterns on the concatenated robot / object clauses); a slot with
//!    exactly one distinct label gets it, two different labels are a contradiction and give
//!    no claim (`null`); for `object.target`, `on_target` wins over `closer` / `opening` /
//!    `closing` (reaching the target while getting closer is consistent).
//! 7. **Stationary cues** ([`STATIONARY_CUES`]) set axes to `static` (see the modes).
//! 8. Unmentioned slots stay `null`.
//!
//! What a cue means depends on the scope it lands in: an approach word ("toward", "approaches",
//! "closer") is `robot.approach = approaching` in a robot clause and
//! `object.target = closer` in an object clause; "open"/"close" is the gripper in a robot
//! clause and the drawer (`object.target = opening/closing`) in an object clause.
//!
//! # [`ParseMode::Reference`]: the paper's parser, traps included
//! - "pick up" reads as `robot.z = up` (the bare word "up" is an up cue).
//! - "The gripper pulls to open the drawer" reads as `robot.gripper = opening` (the clause
//!   before the object noun holds "open").
//! - bare "back" is always backward ("moves back to the start", "back and forth").
//! - Also inherent in word patterns and reproduced: "toward" anywhere in a robot clause is
//!   approaching ("toward the front", "toward the goal"); "right" as an intensifier ("right
//!   above the ball") is a right claim; "closes in on" is a gripper closing; negation is
//!   ignored ("does not move left" = left); intent ("preparing to grasp") counts as closing;
//!   "slows down" / "lines up" are down / up.
//! - The split is always at the first object noun: everything before it is the robot's, even in
//!   "The ball rolls left as the gripper pushes it" (then all of it is the object's).
//! - A sentence with no alias ("Then it moves left.") is the robot's.
//! - A stationarity keyword anywhere in the text sets all object axes to `static`, overriding
//!   direction claims, even "The gripper remains stationary".
//!
//! # [`ParseMode::Improved`]: each fix
//! 1. **Phrasal verbs** are not directions: "pick (it) up", "line up", "set up", "speed up" are
//!    no up claim; "slow down", "settle down" no down claim; "back up" / "backs up" is backward.
//!    So "pick up" is an up claim only when a real vertical cue ("lifts", "raises", "upward",
//!    a bare "up") also appears.
//! 2. **"open/close the drawer"** (also door, lid; determiners skipped) is
//!    `object.target = opening/closing`, never the gripper. In an object clause whose noun cannot
//!    open (ball, puck, cube, ...), "open"/"close" and grasp words go to the gripper
//!    ("The gripper reaches the ball and closes").
//! 3. **"back"** is backward only as a motion particle: "back to/into/toward/onto", "back and
//!    forth", "back of" make no claim; "toward the back" stays backward.
//! 4. **"toward"** with a place ("toward the front/back/left/right") is that direction, not an
//!    approach; "toward/closer to the target/goal" is object-to-target progress, never
//!    arm-to-object approach; "(the ball rolls) toward the gripper" / "away from the gripper" is
//!    `robot.approach` whatever the clause.
//! 5. **"right" as an intensifier** ("right above", "right next to", "right at") is no direction.
//! 6. **Gripper idioms**: "closes in (on)", "closes the gap/distance" are approaching, not a
//!    gripper closing; "close to" (near) is no claim; intent "to grasp/grab/grip" (and
//!    "preparing to lift/pick") is no claim, while "starts to grasp" is closing.
//! 7. **Negation**: "not", "no", "never", "without", "nor", "neither" void the cue words of the
//!    next three tokens (up to a comma or "and/but/while/then/as"): "does not move left" and
//!    "opens without lifting" claim no left / up. Fixed phrases ("no vertical movement" = z
//!    static, "no change in distance") are read first, and "does not move" with no direction
//!    after it stays a stationary cue.
//! 8. **Order-aware split**: a sentence is cut at every change of entity mention, each piece going
//!    to the entity named in it (words before the first mention go to that first entity), so
//!    "The ball rolls left as the gripper pushes it forward" gives object x left and robot y
//!    forward. "left-hand"/"right-hand" is not the robot's hand.
//! 9. **Pronoun carry-over**: a sentence with no alias belongs to the entity of the previous
//!    aliased sentence's subject (its first clause; the robot at the start), so "The gripper
//!    nears the handle. It then closes." is a gripper closing.
//! 10. **Scoped stationarity**: a stationarity cue sets the axes of the entity of its own clause
//!     (so "The gripper remains stationary" is robot x/y/z static), and only the axes with no
//!     direction claim ("The ball stays in place while the drawer slides" cannot erase a claim).
//! 11. A `.` between digits ("0.5") does not split a sentence.
use crate::slots::{
    ApproachLabel, GripperLabel, ObjectSlots, RobotSlots, Slots, TargetLabel, XLabel, YLabel,
    ZLabel,
};
use std::sync::OnceLock;

/// Which parser to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParseMode {
    /// The paper's parser, with its known traps (for comparability with the paper's numbers).
    Reference,
    /// The fixed parser (see the module documentation for each fix).
    Improved,
}

impl ParseMode {
    /// Both modes, reference first.
    pub const ALL: [ParseMode; 2] = [ParseMode::Reference, ParseMode::Improved];

    /// `"reference"` or `"improved"`.
    pub fn as_str(self) -> &'static str {
        match self {
            ParseMode::Reference => "reference",
            ParseMode::Improved => "improved",
        }
    }
}

impl std::fmt::Display for ParseMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Error of [`ParseMode::from_str`](std::str::FromStr::from_str).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UnknownParseMode(pub String);

impl std::fmt::Display for UnknownParseMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "unknown parse mode {:?} (expected reference|improved)",
            self.0
        )
    }
}

impl std::error::Error for UnknownParseMode {}

impl std::str::FromStr for ParseMode {
    type Err = UnknownParseMode;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "reference" | "ref" | "paper" => Ok(ParseMode::Reference),
            "improved" | "fixed" => Ok(ParseMode::Improved),
            _ => Err(UnknownParseMode(s.to_string())),
        }
    }
}

/// Robot aliases (a trailing plural `s` is accepted; "end-effector" tokenizes as "end effector").
pub const ROBOT_ALIASES: &[&str] = &[
    "end effector",
    "gripper",
    "arm",
    "robot",
    "hand",
    "claw",
    "fingers",
    "finger",
];

/// Object aliases for MetaWorld (a trailing plural `s` is accepted).
pub const OBJECT_ALIASES: &[&str] = &[
    "soccer ball",
    "ball",
    "drawer",
    "handle",
    "puck",
    "cube",
    "block",
    "object",
];

/// Object nouns that can open / close (the drawer-task labels of `object.target`).
const OPENABLE: &[&str] = &["drawer", "handle", "door", "lid"];

/// Stationarity phrases ("|" separates alternatives, "?" marks an optional word).
pub const STATIONARY_CUES: &[&str] = &[
    "stationary",
    "motionless",
    "immobile",
    "unmoving",
    "unmoved",
    "remain|remains|remained|remaining|stay|stays|stayed|staying in place",
    "remain|remains|remained|remaining|stay|stays|stayed|staying still|static|put",
    "at rest",
    "not moving",
    "does|do|did not move",
    "no movement|motion",
];

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Entity {
    Robot,
    Object,
}

/// One cue found in the text; its slot depends on the clause's entity.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Claim {
    X(XLabel),
    Y(YLabel),
    Z(ZLabel),
    /// Gripper label (robot scope; grasp = closing, release = opening).
    Grip(GripperLabel),
    /// "open": robot = gripper opening; object = drawer opening.
    Open,
    /// "close": robot = gripper closing; object = drawer closing.
    Close,
    /// Approach word: robot = approaching; object = closer to the target.
    Toward,
    /// Recede word: robot = receding; object = farther from the target.
    Away,
    /// Arm-to-object distance unchanged.
    KeepDistance,
    /// Object-to-target progress (object scope only).
    Target(TargetLabel),
    /// Object-to-target claim whatever the clause ("open the drawer", improved).
    ObjectTarget(TargetLabel),
    /// Arm-to-object claim whatever the clause ("toward the gripper", improved).
    RobotApproach(ApproachLabel),
    /// A stationarity cue.
    Stationary,
}

struct Rule {
    pattern: &'static str,
    claims: &'static [Claim],
}

const fn r(pattern: &'static str, claims: &'static [Claim]) -> Rule {
    Rule { pattern, claims }
}

use Claim::*;

const ROBOT_WORDS: &str =
    "gripper|grippers|arm|arms|robot|robots|hand|hands|claw|claws|fingers|finger|effector";
const DET: &str = "the|a|an|its|this|that|their";

// ---- rule tables -------------------------------------------------------------------------
// Stage "pre" runs before negation (improved) so that phrases such as "no vertical movement"
// or "does not move" are read as static claims and not voided.

fn pre_rules_common() -> Vec<Rule> {
    vec![
        // gripper no change (before "open"/"close"/"grip")
        r(
            "remain|remains|remained|remaining|stay|stays|stayed|staying|keep|keeps|kept|keeping|held|holds|still fully|partially|partly|slightly? open|closed|shut",
            &[Grip(GripperLabel::NoChange)],
        ),
        r(
            "maintain|maintains|maintaining|keep|keeps|keeping|hold|holds|holding its|the|a|his? firm|secure? grip|grasp|hold",
            &[Grip(GripperLabel::NoChange)],
        ),
        r(
            "no change in|to the? openness|opening|grip|gripper|aperture",
            &[Grip(GripperLabel::NoChange)],
        ),
        r(
            "openness|aperture steady|unchanged|constant",
            &[Grip(GripperLabel::NoChange)],
        ),
        r("steady|unchanged", &[Grip(GripperLabel::NoChange)]),
        // arm-to-object distance unchanged
        r("no change in|to the? distance", &[KeepDistance]),
        r(
            "maintain|maintains|maintaining|keep|keeps|keeping the|its|a? same|constant|steady? distance",
            &[KeepDistance],
        ),
        r("same|constant distance", &[KeepDistance]),
        // per-axis static
        r(
            "no lateral|sideways|left|right or|and? left|right? movement|motion|change|displacement?",
            &[X(XLabel::Static)],
        ),
        r(
            "no forward|backward|depth or|and? forward|backward|back? movement|motion|change|displacement?",
            &[Y(YLabel::Static)],
        ),
        r(
            "no vertical|up|upward|downward|down or|and? up|down? movement|motion|change|displacement?",
            &[Z(ZLabel::Static)],
        ),
        r(
            "no change in height",
            &[Z(ZLabel::Static)],
        ),
        r(
            "maintain|maintains|maintaining|keep|keeps|keeping its|the|a? same|constant? height",
            &[Z(ZLabel::Static)],
        ),
        r("same|constant height|level", &[Z(ZLabel::Static)]),
        // target: on target (before the generic approach words)
        r("on target", &[Target(TargetLabel::OnTarget)]),
        r(
            "reach|reaches|reached|reaching|at|on|in|into|inside|enters|enter|entering the|its target|goal position|zone|area?",
            &[Target(TargetLabel::OnTarget)],
        ),
    ]
}

fn stationary_rules() -> Vec<Rule> {
    STATIONARY_CUES
        .iter()
        .map(|p| r(p, &[Stationary]))
        .collect()
}

fn main_rules_common() -> Vec<Rule> {
    vec![
        r("to the left", &[X(XLabel::Left)]),
        r("to the right", &[X(XLabel::Right)]),
        r("left|leftward|leftwards|-x", &[X(XLabel::Left)]),
        r("right|rightward|rightwards|+x", &[X(XLabel::Right)]),
        r("forward|forwards|ahead|+y", &[Y(YLabel::Forward)]),
        r("back|backward|backwards|rearward|rearwards|-y", &[Y(YLabel::Backward)]),
        r(
            "up|upward|upwards|lift|lifts|lifted|lifting|raise|raises|raised|raising|rise|rises|rising|ascend|ascends|ascending|elevate|elevates|elevating|+z",
            &[Z(ZLabel::Up)],
        ),
        r(
            "down|downward|downwards|lower|lowers|lowered|lowering|descend|descends|descending|drop|drops|dropped|dropping|-z",
            &[Z(ZLabel::Down)],
        ),
        r("let|lets|letting go", &[Grip(GripperLabel::Opening)]),
        r(
            "release|releases|released|releasing|widen|widens|widening",
            &[Grip(GripperLabel::Opening)],
        ),
        r(
            "grasp|grasps|grasped|grasping|grip|grips|gripped|gripping|grab|grabs|grabbed|grabbing|clamp|clamps|clamping|squeeze|squeezes|squeezing|pinch|pinches|pinching",
            &[Grip(GripperLabel::Closing)],
        ),
        r("open|opens|opened|opening", &[Open]),
        r("close|closes|closed|closing|shut|shuts|shutting", &[Close]),
        r("farther|further from|away", &[Away]),
        r("farther|away", &[Away]),
        r(
            "retreat|retreats|retreating|recede|recedes|receding|withdraw|withdraws|withdrawing",
            &[Away],
        ),
        r(
            "approach|approaches|approached|approaching|toward|towards|closer|nearer",
            &[Toward],
        ),
    ]
}

fn reference_pre() -> Vec<Rule> {
    let mut v = pre_rules_common();
    v.extend(stationary_rules());
    v
}

fn reference_main() -> Vec<Rule> {
    let mut v = vec![
        // The spec's forward pattern; the approach regex matches "toward" independently.
        r("toward|towards the front", &[Y(YLabel::Forward), Toward]),
    ];
    v.extend(main_rules_common());
    v
}

fn improved_pre() -> Vec<Rule> {
    pre_rules_common()
}

/// Improved rules that run after negation: stationarity ("does not move" stays a stationary
/// cue unless a direction follows it) and the approach idioms of fix 6.
fn improved_mid() -> Vec<Rule> {
    let mut v = stationary_rules();
    v.extend([
        r(
            "hold|holds|holding|maintain|maintains|maintaining its? position",
            &[Stationary],
        ),
        // fix 6
        r("close|closes|closing|closed in on?", &[Toward]),
        r("close|closes|closing|closed the gap|distance", &[Toward]),
    ]);
    v
}

fn improved_main() -> Vec<Rule> {
    const PLACE: &str = "front|back|rear|left|right|top|bottom|side|center|centre|middle|edge|base|table|camera|start|origin|wall";
    let leaked = |s: String| -> &'static str { Box::leak(s.into_boxed_str()) };
    let mut v = vec![
        // fix 1: phrasal verbs
        r("back|backs|backed|backing up", &[Y(YLabel::Backward)]),
        r("back|backs|backed|backing away|off", &[Y(YLabel::Backward), Away]),
        r(
            "pick|picks|picked|picking it|them|the? up",
            &[],
        ),
        r(
            "line|lines|lined|lining|set|sets|setting|speed|speeds|sped|speeding it|itself? up",
            &[],
        ),
        r(
            "slow|slows|slowed|slowing|settle|settles|settled|settling|calm|calms|calmed|calming down",
            &[],
        ),
        // fix 3: "back" that is no backward motion
        r("back and forth", &[]),
        r(
            "back to|into|toward|towards|onto|over the|its|a|an|their|his|her|start|original|initial|starting|where|neutral|home|rest",
            &[],
        ),
        r("back of", &[]),
        // fix 4: "toward" + place / target / robot
        r("toward|towards the|its? front", &[Y(YLabel::Forward)]),
        r("toward|towards the|its? back|rear", &[Y(YLabel::Backward)]),
        r("toward|towards the|its? left", &[X(XLabel::Left)]),
        r("toward|towards the|its? right", &[X(XLabel::Right)]),
        r(
            "toward|towards the|its target|goal",
            &[Target(TargetLabel::Closer)],
        ),
        r(
            "closer|nearer to the|its target|goal",
            &[Target(TargetLabel::Closer)],
        ),
        r(
            "approach|approaches|approached|approaching the|its target|goal",
            &[Target(TargetLabel::Closer)],
        ),
        r(
            "away|farther|further from the|its target|goal",
            &[Target(TargetLabel::Farther)],
        ),
        r(
            leaked(format!("toward|towards the|its? {ROBOT_WORDS}")),
            &[RobotApproach(ApproachLabel::Approaching)],
        ),
        r(
            leaked(format!("closer|nearer to the|its? {ROBOT_WORDS}")),
            &[RobotApproach(ApproachLabel::Approaching)],
        ),
        r(
            leaked(format!("away|farther|further from the|its? {ROBOT_WORDS}")),
            &[RobotApproach(ApproachLabel::Receding)],
        ),
        r(leaked(format!("toward|towards the|its? {PLACE}")), &[]),
        // fix 5: "right" as an intensifier
        r(
            "right above|below|over|under|underneath|next|beside|behind|in|at|on|into|onto|before|after|away|now|there|here|against|up|down|near|by",
            &[],
        ),
        // fix 6: gripper idioms
        r("close to", &[]),
        r(
            "start|starts|started|starting|begin|begins|began|beginning to grasp|grip|grab|close",
            &[Grip(GripperLabel::Closing)],
        ),
        r(
            "prepare|prepares|preparing|ready|about|attempting|attempts|aiming|aims|trying|tries to lift|raise|lower|pick|grasp|grab|grip",
            &[],
        ),
        r("to grasp|grab|grip", &[]),
        r("for grasping|gripping", &[]),
        r("for a|the grasp|grip", &[]),
    ];
    v.extend(main_rules_common());
    v
}

// ---- pattern matching --------------------------------------------------------------------

struct PatTok {
    alts: Vec<String>,
    optional: bool,
}

struct Compiled {
    pats: Vec<Vec<PatTok>>,
    claims: Vec<&'static [Claim]>,
}

fn compile(rules: Vec<Rule>) -> Compiled {
    let mut pats = Vec::new();
    let mut claims = Vec::new();
    for rule in rules {
        let toks = rule
            .pattern
            .split_whitespace()
            .map(|t| {
                let (body, optional) = match t.strip_suffix('?') {
                    Some(b) => (b, true),
                    None => (t, false),
                };
                let alts = body
                    .split('|')
                    .flat_map(|a| {
                        if a == "DET" {
                            DET.split('|').map(str::to_string).collect::<Vec<_>>()
                        } else {
                            vec![a.to_string()]
                        }
                    })
                    .collect();
                PatTok { alts, optional }
            })
            .collect();
        pats.push(toks);
        claims.push(rule.claims);
    }
    Compiled { pats, claims }
}

struct Tables {
    reference_pre: Compiled,
    reference_main: Compiled,
    improved_pre: Compiled,
    improved_mid: Compiled,
    improved_main: Compiled,
    /// First words of the improved main rules: what a negator can void.
    cue_words: Vec<String>,
}

fn tables() -> &'static Tables {
    static T: OnceLock<Tables> = OnceLock::new();
    T.get_or_init(|| Tables {
        reference_pre: compile(reference_pre()),
        reference_main: compile(reference_main()),
        improved_pre: compile(improved_pre()),
        improved_mid: compile(improved_mid()),
        improved_main: compile(improved_main()),
        cue_words: {
            let main = compile(improved_main());
            let mut w: Vec<String> = main
                .pats
                .iter()
                .filter_map(|p| p.first())
                .flat_map(|t| t.alts.iter().cloned())
                .filter(|a| !["to", "for", "the", "a", "no"].contains(&a.as_str()))
                .collect();
            w.sort();
            w.dedup();
            w
        },
    })
}

/// End of a match of `pat[k..]` starting at token `pos`, or `None`.
fn match_at(toks: &[String], masked: &[bool], pos: usize, pat: &[PatTok]) -> Option<usize> {
    let Some(first) = pat.first() else {
        return Some(pos);
    };
    if pos < toks.len() && !masked[pos] && first.alts.iter().any(|a| *a == toks[pos]) {
        if let Some(end) = match_at(toks, masked, pos + 1, &pat[1..]) {
            return Some(end);
        }
    }
    if first.optional {
        return match_at(toks, masked, pos, &pat[1..]);
    }
    None
}

/// Apply the rules in order; each match masks its tokens and records its claims at its start.
fn apply(table: &Compiled, toks: &[String], masked: &mut [bool], out: &mut Vec<(usize, Claim)>) {
    for (pat, claims) in table.pats.iter().zip(&table.claims) {
        let mut i = 0;
        while i < toks.len() {
            match match_at(toks, masked, i, pat) {
                Some(end) if end > i => {
                    for m in &mut masked[i..end] {
                        *m = true;
                    }
                    out.extend(claims.iter().map(|c| (i, *c)));
                    i = end;
                }
                _ => i += 1,
            }
        }
    }
}

/// Improved fix 7: a negator voids the cue words among the next three tokens (stopping at a
/// comma or a conjunction): the negator and the window up to the last cue word are masked. A
/// negator with no cue word in reach is left alone, so "does not move" stays a stationary cue.
fn apply_negation(toks: &[String], masked: &mut [bool], cue_words: &[String]) {
    const NEG: &[&str] = &["not", "no", "never", "without", "nor", "neither"];
    const STOP: &[&str] = &[",", "and", "but", "while", "then", "as", "whereas"];
    for i in 0..toks.len() {
        if masked[i] || !NEG.contains(&toks[i].as_str()) {
            continue;
        }
        let mut last_cue = None;
        for j in i + 1..(i + 4).min(toks.len()) {
            if STOP.contains(&toks[j].as_str()) {
                break;
            }
            if !masked[j] && cue_words.binary_search(&toks[j]).is_ok() {
                last_cue = Some(j);
            }
        }
        if let Some(end) = last_cue {
            for m in &mut masked[i..=end] {
                *m = true;
            }
        }
    }
}

/// Improved fix 2: "open/close the drawer" is the drawer's target, not the gripper.
fn apply_openable_object(toks: &[String], masked: &mut [bool], out: &mut Vec<(usize, Claim)>) {
    const OPEN: &[&str] = &["open", "opens", "opened", "opening"];
    const CLOSE: &[&str] = &[
        "close", "closes", "closed", "closing", "shut", "shuts", "shutting",
    ];
    for i in 0..toks.len() {
        if masked[i] {
            continue;
        }
        let label = if OPEN.contains(&toks[i].as_str()) {
            TargetLabel::Opening
        } else if CLOSE.contains(&toks[i].as_str()) {
            TargetLabel::Closing
        } else {
            continue;
        };
        let mut j = i + 1;
        while j < toks.len() && DET.split('|').any(|d| d == toks[j]) {
            j += 1;
        }
        if j < toks.len() && is_word(&toks[j], OPENABLE) {
            masked[i] = true;
            out.push((i, ObjectTarget(label)));
        }
    }
}

fn is_word(tok: &str, words: &[&str]) -> bool {
    words
        .iter()
        .any(|w| tok == *w || tok.strip_suffix('s') == Some(w))
}

// ---- text handling -----------------------------------------------------------------------

fn strip_tags(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(start) = rest.find('<') {
        match rest[start..].find('>') {
            Some(len) => {
                out.push_str(&rest[..start]);
                out.push(' ');
                rest = &rest[start + len + 1..];
            }
            None => break,
        }
    }
    out.push_str(rest);
    out
}

fn split_sentences(text: &str, mode: ParseMode) -> Vec<String> {
    let chars: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let mut cur = String::new();
    for (i, &c) in chars.iter().enumerate() {
        let is_delim = matches!(c, '.' | ';' | '!' | '?');
        let decimal = mode == ParseMode::Improved
            && c == '.'
            && i > 0
            && chars[i - 1].is_ascii_digit()
            && chars.get(i + 1).is_some_and(|n| n.is_ascii_digit());
        if is_delim && !decimal {
            out.push(std::mem::take(&mut cur));
        } else {
            cur.push(c);
        }
    }
    out.push(cur);
    out.retain(|s| !s.trim().is_empty());
    out
}

fn tokenize(sentence: &str) -> Vec<String> {
    let chars: Vec<char> = sentence.chars().collect();
    let mut toks: Vec<String> = Vec::new();
    let mut cur = String::new();
    let flush = |cur: &mut String, toks: &mut Vec<String>| {
        if !cur.is_empty() {
            toks.push(std::mem::take(cur));
        }
    };
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        let next = chars.get(i + 1).copied();
        let after = chars.get(i + 2).copied();
        let boundary = |ch: Option<char>| ch.is_none_or(|ch| !ch.is_alphanumeric());
        if c.is_alphanumeric() {
            cur.push(c);
        } else if (c == '\'' || c == '\u{2019}') && next == Some('s') && boundary(after) {
            // possessive 's
            flush(&mut cur, &mut toks);
            i += 2;
            continue;
        } else if (c == '\'' || c == '\u{2019}')
            && next == Some('t')
            && boundary(after)
            && cur.ends_with('n')
        {
            cur.pop();
            flush(&mut cur, &mut toks);
            toks.push("not".to_string());
            i += 2;
            continue;
        } else if (c == '+' || c == '-')
            && cur.is_empty()
            && next.is_some_and(|n| matches!(n, 'x' | 'y' | 'z'))
            && boundary(after)
        {
            toks.push(format!("{c}{}", next.unwrap_or('x')));
            i += 2;
            continue;
        } else {
            flush(&mut cur, &mut toks);
            if c == ',' {
                toks.push(",".to_string());
            }
        }
        i += 1;
    }
    flush(&mut cur, &mut toks);
    toks
}

/// Alias mentions: (token index, entity, alias head word).
fn mentions(toks: &[String], mode: ParseMode) -> Vec<(usize, Entity, String)> {
    let mut out = Vec::new();
    let mut i = 0;
    'outer: while i < toks.len() {
        for (aliases, entity) in [
            (ROBOT_ALIASES, Entity::Robot),
            (OBJECT_ALIASES, Entity::Object),
        ] {
            // two-word aliases first (they come first in the lists)
            for alias in aliases.iter() {
                let words: Vec<&str> = alias.split(' ').collect();
                if i + words.len() > toks.len() {
                    continue;
                }
                let last = words.len() - 1;
                let ok = words.iter().enumerate().all(|(k, w)| {
                    let t = &toks[i + k];
                    t == w || (k == last && t.strip_suffix('s') == Some(w))
                });
                if !ok {
                    continue;
                }
                if mode == ParseMode::Improved
                    && entity == Entity::Robot
                    && words[0] == "hand"
                    && i > 0
                    && (toks[i - 1] == "left" || toks[i - 1] == "right")
                {
                    continue; // "left-hand side"
                }
                out.push((i, entity, words[last].to_string()));
                i += words.len();
                continue 'outer;
            }
        }
        i += 1;
    }
    out
}

/// A clause: tokens `[start, end)` attributed to `entity` (`noun` = its object alias, if any).
struct Clause {
    start: usize,
    end: usize,
    entity: Entity,
    noun: Option<String>,
}

fn clauses(
    toks: &[String],
    mode: ParseMode,
    carry: &mut Entity,
    carry_noun: &mut Option<String>,
) -> Vec<Clause> {
    let ms = mentions(toks, mode);
    let n = toks.len();
    let has_robot = ms.iter().any(|m| m.1 == Entity::Robot);
    let first_object = ms.iter().find(|m| m.1 == Entity::Object);
    match mode {
        ParseMode::Reference => match (has_robot, first_object) {
            (true, Some(obj)) => vec![
                Clause {
                    start: 0,
                    end: obj.0,
                    entity: Entity::Robot,
                    noun: None,
                },
                Clause {
                    start: obj.0,
                    end: n,
                    entity: Entity::Object,
                    noun: Some(obj.2.clone()),
                },
            ],
            (false, Some(obj)) => vec![Clause {
                start: 0,
                end: n,
                entity: Entity::Object,
                noun: Some(obj.2.clone()),
            }],
            // robot only, or no alias at all: the robot's
            _ => vec![Clause {
                start: 0,
                end: n,
                entity: Entity::Robot,
                noun: None,
            }],
        },
        ParseMode::Improved => {
            if ms.is_empty() {
                return vec![Clause {
                    start: 0,
                    end: n,
                    entity: *carry,
                    noun: carry_noun.clone(),
                }];
            }
            let mut out: Vec<Clause> = Vec::new();
            for (pos, entity, noun) in &ms {
                let noun = (*entity == Entity::Object).then(|| noun.clone());
                match out.last_mut() {
                    Some(last) if last.entity == *entity => {}
                    Some(last) => {
                        last.end = *pos;
                        out.push(Clause {
                            start: *pos,
                            end: n,
                            entity: *entity,
                            noun,
                        });
                    }
                    None => out.push(Clause {
                        start: 0,
                        end: n,
                        entity: *entity,
                        noun,
                    }),
                }
            }
            // the subject (first clause) is the likeliest antecedent of a later pronoun
            if let Some(first) = out.first() {
                *carry = first.entity;
            }
            if let Some(noun) = out.iter().rev().find_map(|c| c.noun.clone()) {
                *carry_noun = Some(noun);
            }
            out
        }
    }
}

// ---- resolution --------------------------------------------------------------------------

/// The distinct labels claimed for one slot.
struct Pool<T>(Vec<T>);

impl<T: PartialEq + Copy> Pool<T> {
    fn new() -> Self {
        Pool(Vec::new())
    }
    fn push(&mut self, l: T) {
        if !self.0.contains(&l) {
            self.0.push(l);
        }
    }
    fn resolve(&self) -> Option<T> {
        match self.0.as_slice() {
            [one] => Some(*one),
            _ => None,
        }
    }
}

struct Pools {
    rx: Pool<XLabel>,
    ry: Pool<YLabel>,
    rz: Pool<ZLabel>,
    grip: Pool<GripperLabel>,
    appr: Pool<ApproachLabel>,
    ox: Pool<XLabel>,
    oy: Pool<YLabel>,
    oz: Pool<ZLabel>,
    target: Pool<TargetLabel>,
    robot_stationary: bool,
    object_stationary: bool,
}

fn resolve_target(p: &Pool<TargetLabel>) -> Option<TargetLabel> {
    if p.0.contains(&TargetLabel::OnTarget) && !p.0.contains(&TargetLabel::Farther) {
        Some(TargetLabel::OnTarget)
    } else {
        p.resolve()
    }
}

/// Parse a description into slots (see the module documentation for both modes).
pub fn g_parse(text: &str, mode: ParseMode) -> Slots {
    let t = tables();
    let (pre, main) = match mode {
        ParseMode::Reference => (&t.reference_pre, &t.reference_main),
        ParseMode::Improved => (&t.improved_pre, &t.improved_main),
    };
    let lowered = strip_tags(text).to_lowercase();
    let mut p = Pools {
        rx: Pool::new(),
        ry: Pool::new(),
        rz: Pool::new(),
        grip: Pool::new(),
        appr: Pool::new(),
        ox: Pool::new(),
        oy: Pool::new(),
        oz: Pool::new(),
        target: Pool::new(),
        robot_stationary: false,
        object_stationary: false,
    };
    let mut carry = Entity::Robot;
    let mut carry_noun: Option<String> = None;
    for sentence in split_sentences(&lowered, mode) {
        let toks = tokenize(&sentence);
        if toks.is_empty() {
            continue;
        }
        let cls = clauses(&toks, mode, &mut carry, &mut carry_noun);
        let mut masked = vec![false; toks.len()];
        let mut claims = Vec::new();
        apply(pre, &toks, &mut masked, &mut claims);
        if mode == ParseMode::Improved {
            apply_negation(&toks, &mut masked, &t.cue_words);
            apply_openable_object(&toks, &mut masked, &mut claims);
            apply(&t.improved_mid, &toks, &mut masked, &mut claims);
        }
        apply(main, &toks, &mut masked, &mut claims);
        for (pos, claim) in claims {
            let Some(cl) = cls.iter().find(|c| c.start <= pos && pos < c.end) else {
                continue;
            };
            assign(&mut p, cl, claim, mode);
        }
    }
    let mut slots = Slots {
        robot: RobotSlots {
            x: p.rx.resolve(),
            y: p.ry.resolve(),
            z: p.rz.resolve(),
            gripper: p.grip.resolve(),
            approach: p.appr.resolve(),
        },
        object: ObjectSlots {
            x: p.ox.resolve(),
            y: p.oy.resolve(),
            z: p.oz.resolve(),
            target: resolve_target(&p.target),
        },
    };
    match mode {
        ParseMode::Reference => {
            if p.robot_stationary || p.object_stationary {
                slots.object.x = Some(XLabel::Static);
                slots.object.y = Some(YLabel::Static);
                slots.object.z = Some(ZLabel::Static);
            }
        }
        ParseMode::Improved => {
            if p.robot_stationary {
                fill_static(&mut slots.robot.x, &p.rx, XLabel::Static);
                fill_static(&mut slots.robot.y, &p.ry, YLabel::Static);
                fill_static(&mut slots.robot.z, &p.rz, ZLabel::Static);
            }
            if p.object_stationary {
                fill_static(&mut slots.object.x, &p.ox, XLabel::Static);
                fill_static(&mut slots.object.y, &p.oy, YLabel::Static);
                fill_static(&mut slots.object.z, &p.oz, ZLabel::Static);
            }
        }
    }
    slots
}

/// Set `static` on an axis that received no claim at all.
fn fill_static<T>(slot: &mut Option<T>, pool: &Pool<T>, label: T) {
    if pool.0.is_empty() {
        *slot = Some(label);
    }
}

fn assign(p: &mut Pools, cl: &Clause, claim: Claim, mode: ParseMode) {
    let improved = mode == ParseMode::Improved;
    let openable = cl.noun.as_deref().is_some_and(|n| OPENABLE.contains(&n));
    match (cl.entity, claim) {
        (_, ObjectTarget(l)) => p.target.push(l),
        (_, RobotApproach(l)) => p.appr.push(l),
        (Entity::Robot, X(l)) => p.rx.push(l),
        (Entity::Robot, Y(l)) => p.ry.push(l),
        (Entity::Robot, Z(l)) => p.rz.push(l),
        (Entity::Object, X(l)) => p.ox.push(l),
        (Entity::Object, Y(l)) => p.oy.push(l),
        (Entity::Object, Z(l)) => p.oz.push(l),
        (Entity::Robot, Grip(l)) => p.grip.push(l),
        (Entity::Object, Grip(l)) => {
            if improved && l != GripperLabel::NoChange {
                p.grip.push(l);
            }
        }
        (Entity::Robot, Open) => p.grip.push(GripperLabel::Opening),
        (Entity::Robot, Close) => p.grip.push(GripperLabel::Closing),
        (Entity::Object, Open) => {
            if improved && !openable {
                p.grip.push(GripperLabel::Opening)
            } else {
                p.target.push(TargetLabel::Opening)
            }
        }
        (Entity::Object, Close) => {
            if improved && !openable {
                p.grip.push(GripperLabel::Closing)
            } else {
                p.target.push(TargetLabel::Closing)
            }
        }
        (Entity::Robot, Toward) => p.appr.push(ApproachLabel::Approaching),
        (Entity::Robot, Away) => p.appr.push(ApproachLabel::Receding),
        (Entity::Robot, KeepDistance) => p.appr.push(ApproachLabel::NoChange),
        (Entity::Object, Toward) => p.target.push(TargetLabel::Closer),
        (Entity::Object, Away) => p.target.push(TargetLabel::Farther),
        (Entity::Object, KeepDistance) => {
            if improved {
                p.appr.push(ApproachLabel::NoChange)
            }
        }
        (Entity::Object, Target(l)) => p.target.push(l),
        (Entity::Robot, Target(_)) => {}
        (Entity::Robot, Stationary) => p.robot_stationary = true,
        (Entity::Object, Stationary) => p.object_stationary = true,
    }
}
