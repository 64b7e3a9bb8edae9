"""tokenizer stage: not implemented yet (see the open issues)."""
