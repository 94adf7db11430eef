"""The runtime's command modules (m3vsnet infer, info, convert, synth) and their argument types."""
