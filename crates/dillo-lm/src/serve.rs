//! OpenAI-compatible server (see below).
