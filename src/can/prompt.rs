//! Turning a CAN snapshot into the text the model reads.
//!
//! The template belongs to the model pack: a fine-tuned model expects the exact wording it was
//! trained on, so a pack ships its own template and this default is only the fallback. The
//! template sees every snapshot field under its CSV name (absent optional fields are `none`)
//! plus `guided` (whether lane masks accompany the frame),
//! and is rendered with strict undefined handling, so a template that names a field that does
//! not exist fails when the pack is loaded, not on the first request.

use anyhow::{Context, Result};
use minijinja::{Environment, UndefinedBehavior, Value};

use super::CanSnapshot;

/// The default prompt: the signals LKA failure depends on, then the question and answer format.
pub const DEFAULT_TEMPLATE: &str = include_str!("default_prompt.j2");

/// A compiled prompt template.
#[derive(Debug)]
pub struct PromptTemplate {
    env: Environment<'static>,
}

const TEMPLATE_NAME: &str = "prompt";

impl PromptTemplate {
    /// Compiles `source` and renders it once on an example snapshot, so mistakes show at load.
    pub fn new(source: &str) -> Result<Self> {
        let mut env = Environment::new();
        env.set_undefined_behavior(UndefinedBehavior::Strict);
        env.set_trim_blocks(true);
        env.set_lstrip_blocks(true);
        env.add_template_owned(TEMPLATE_NAME, source.to_string())
            .context("compiling the prompt template")?;
        let template = PromptTemplate { env };
        template
            .render(&CanSnapshot::example(), true)
            .context("rendering the prompt template on an example snapshot")?;
        Ok(template)
    }

    pub fn default_template() -> Self {
        Self::new(DEFAULT_TEMPLATE).expect("the built-in prompt template renders")
    }

    /// The prompt text for one snapshot; `guided` says whether lane-mask images accompany the
    /// frame (the template sees it as `guided`).
    pub fn render(&self, snapshot: &CanSnapshot, guided: bool) -> Result<String> {
        let template = self.env.get_template(TEMPLATE_NAME)?;
        let ctx = minijinja::context! { guided => guided, ..Value::from_serialize(snapshot) };
        let text = template
            .render(ctx)
            .context("rendering the prompt template")?;
        Ok(text.trim().to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_template_states_the_signals() {
        let text = PromptTemplate::default_template()
            .render(&CanSnapshot::example(), true)
            .unwrap();
        assert!(text.contains("lane-detection masks"), "{text}");
        assert!(text.contains("17.08 m/s"), "{text}");
        assert!(text.contains("left 0.922"), "{text}");
        assert!(text.contains("Lateral control (LKA) is active"), "{text}");
        assert!(
            text.ends_with("Answer \"Yes. <reason>\" or \"No.\""),
            "{text}"
        );

        let mut snap = CanSnapshot::example();
        snap.op_lat_enable = false;
        snap.op_state_steer_angle = None;
        let text = PromptTemplate::default_template()
            .render(&snap, false)
            .unwrap();
        assert!(!text.contains("lane-detection masks"), "{text}");
        assert!(text.contains("is not active"), "{text}");
        assert!(!text.contains("Steering-wheel angle"), "{text}");
    }

    #[test]
    fn template_naming_an_unknown_field_fails_at_load() {
        let err = PromptTemplate::new("speed {{ vego }}").unwrap_err();
        assert!(format!("{err:#}").contains("example snapshot"), "{err:#}");
        assert!(PromptTemplate::new("{% if %}").is_err());
    }
}
