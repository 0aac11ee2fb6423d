"""Runs collection sessions: background pass, object rounds, operator prompts, resume."""
