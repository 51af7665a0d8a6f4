//! World generator.
