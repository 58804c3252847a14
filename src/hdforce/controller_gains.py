"""The gains a configuration's controllers run with: its gains file when fresh, else new ones.

:mod:`hdforce.gains` holds the gains (data, YAML, fingerprint), :mod:`hdforce.lmi` synthesizes
them; this module is above both, so neither imports the other's user.
"""

from __future__ import annotations

import logging
from pathlib import Path

from hdforce.config import Config
from hdforce.gains import Gains, load_gains, synthesis_fingerprint

_log = logging.getLogger(__name__)


def gains_for(config: Config) -> Gains:
    """Gains matching ``config``: load ``controller.gains_file`` when set and fresh, else
    synthesize.

    A relative ``gains_file`` is resolved against the configuration file's directory. A set
    gains file that is missing or stale (its fingerprint does not match
    ``controller.synthesis``) is not used: the gains are synthesized afresh and a warning is
    logged (logger ``hdforce.controller_gains``), so that a node always runs with gains that
    match its configuration. A file that exists but is malformed is an error.

    Raises
    ------
    GainsError
        The gains file exists but is malformed.
    SynthesisError
        The synthesis fails.
    """
    # lmi (and with it cvxpy, ~1.7 s to import) is loaded only when a synthesis is needed:
    # a joint module given a fresh gains file never pays for it. No cycle: lmi imports
    # hdforce.gains, not this module.
    from hdforce.lmi import synthesize

    gf = config.controller.gains_file
    if gf is not None:
        path = Path(gf)
        if not path.is_absolute():
            path = Path(config.path).resolve().parent / path
        if not path.exists():
            _log.warning("%s: gains file not found; synthesizing gains", path)
        else:
            g = load_gains(path)
            if g.fingerprint == synthesis_fingerprint(config.controller.synthesis):
                return g
            _log.warning("%s: stale gains (controller.synthesis changed); synthesizing gains "
                         "(regenerate with hdforce gains --config %s --out %s)",
                         path, config.path, path)
    return synthesize(config.controller.synthesis)
