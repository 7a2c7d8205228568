//! mtro-engine
