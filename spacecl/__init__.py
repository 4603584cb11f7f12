"""The bottom of the tower: typed errors and the project's paths, shared by `codegen` and `runtime`.

Nothing here imports anything beyond the standard library, and nothing here imports `codegen` or `runtime`:
`runtime` may use `codegen` (the model file's parameter names), never the other way round.
"""
