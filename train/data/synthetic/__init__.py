"""The synthetic world: procedural songs, a rule-based choreographer, a drawn dancer."""
