//! The Gemma chat template.
//!
//! ```text
//! <bos><start_of_turn>user
//! {system}\n\n{user}<end_of_turn>
//! <start_of_turn>model
//! {assistant}<end_of_turn>
//! <start_of_turn>model
//! ```
//! A system message is merged into the first user turn (Gemma has no system role); `assistant` is written
//! as `model`; contents are trimmed as in the Hugging Face template.

use serde::{Deserialize, Serialize};

use crate::error::{LmError, Result};

/// One chat message (`role`: `system`, `user`, `assistant` or `model`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ChatMessage {
    /// The speaker.
    pub role: String,
    /// The text.
    pub content: String,
}

impl ChatMessage {
    /// Convenience constructor.
    pub fn new(role: &str, content: &str) -> Self {
        ChatMessage {
            role: role.into(),
            content: content.into(),
        }
    }
}

/// Renders messages with the Gemma template (BOS included as the text `<bos>`, which the tokenizer maps to
/// its control token). With `add_generation_prompt`, ends with `<start_of_turn>model\n`.
pub fn apply_chat_template(
    messages: &[ChatMessage],
    add_generation_prompt: bool,
) -> Result<String> {
    let mut out = String::from("<bos>");
    let mut system: Option<String> = None;
    let mut first_user = true;
    for m in messages {
        let role = match m.role.as_str() {
            "system" => {
                system = Some(m.content.trim().to_string());
                continue;
            }
            "user" => "user",
            "assistant" | "model" => "model",
            r => return Err(LmError::Invalid(format!("unknown chat role {r}"))),
        };
        out.push_str("<start_of_turn>");
        out.push_str(role);
        out.push('\n');
        if role == "user" && first_user {
            if let Some(s) = system.take() {
                out.push_str(&s);
                out.push_str("\n\n");
            }
            first_user = false;
        }
        out.push_str(m.content.trim());
        out.push_str("<end_of_turn>\n");
    }
    if add_generation_prompt {
        out.push_str("<start_of_turn>model\n");
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gemma_template() {
        let msgs = vec![
            ChatMessage::new("system", "Be brief."),
            ChatMessage::new("user", " Hi "),
            ChatMessage::new("assistant", "Hello."),
            ChatMessage::new("user", "Move?"),
        ];
        let s = apply_chat_template(&msgs, true).unwrap();
        assert_eq!(
            s,
            "<bos><start_of_turn>user\nBe brief.\n\nHi<end_of_turn>\n<start_of_turn>model\nHello.<end_of_turn>\n\
             <start_of_turn>user\nMove?<end_of_turn>\n<start_of_turn>model\n"
        );
        assert!(apply_chat_template(&[ChatMessage::new("tool", "x")], false).is_err());
    }
}
