"""The closed-loop PID tuning benchmark (section 4.1 of the paper).

Modules: `cases` (frozen pools, hashes), `generator` (S6 pools), `prompts`
(diagnosis rules, variants, demonstrations), `agents` (imc, identify, openai, hf),
`loop` (resumable tuning rounds), `report` and `plots`. Command line:
`python -m benchmark --help`. Nothing is imported here, so `benchmark.prompts` loads
without JAX.
"""
