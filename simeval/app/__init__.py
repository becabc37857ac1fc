"""The shell: the CLI and its commands, the episode runner, the policy adapter and the model zoo.

The only layer (with `simeval.gym`) that imports both `scenarios` and `predictors`; see pyproject.toml's
import-linter contracts.
"""
