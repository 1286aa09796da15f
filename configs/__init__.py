"""The shipped chains (``<name>.toml``), their shared base (``base/``) and the accuracy cases (``cases/``), as
package data: :func:`smarttrack.pipelines.chain.chain_path` finds a chain here by name."""
