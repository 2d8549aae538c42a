"""The pipeline's stages, each one module with the same contract (docs/architecture.md):

    NAME, CODE_VERSION, Options (a pydantic model in orchard_yield.config)
    run(ws, options, *, source=None, force=False, dry_run=False, executor=None) -> Plan

A stage reads only documented files of earlier stages in the workspace (``ws.output(stage, key)``)
and writes its own folder and manifest through ``orchard_yield.runtime.workspace.run_stage``."""
