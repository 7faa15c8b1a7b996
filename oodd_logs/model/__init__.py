"""Snippets and the dynamics model: feature encoding, the masked-reconstruction gMLP, its errors, the artifact."""
