"""annotate stage: task clips and steps of episodes, human review, language augmentation, dedup.

Labels are v1 sidecars (``schemas/labels_v1.md``); MCAPs are never rewritten. Modules, one job each:
``signals`` (per-frame motion), ``motion`` (strokes, gripper actions), ``clips`` (stage 1),
``atoms`` (one arm's strokes and gripper actions, labelled), ``steps`` (stage 2: the arms on
one timeline), ``propose`` (labels documents), ``backends`` / ``vlm`` (labellers),
``sidecar`` (paths, human edits, idempotent writes), ``pipeline`` (the stages over many episodes,
with accounts), ``review`` (export / import), ``augment`` (grammar variants), ``paraphrase`` (LLM
variants, checked and cached), ``chat`` (the OpenAI-compatible client of ``vlm`` and
``paraphrase``), ``textsim`` (normalisation, the lexical and semantic matchers), ``frames`` (a
sentence's actions, objects and hand), ``agreement`` (whether two frames may be one instruction),
``senses`` (word similarity where the tables end), ``embed`` (the packaged sentence-embedding
model), ``dedup``, ``cli`` (``umi annotate``).

For the demo: :func:`annotate.pipeline.label_folder` (tasks + steps + augment into a labels folder).
"""
