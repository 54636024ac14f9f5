"""The white-box message interpreter (paper section 4.4 and appendix, SPEC.md section 6).

A decoder trained to read the cooperative agents' messages back into what they see tells how
truthful a message is: the lower its mAP on the self-interested agent's messages, the less they say
what that agent sees. ``samples`` collects and splits (message, target, mask) samples, ``decoder``
holds the network, its masked loss, training and mAP, ``figures`` the pictures and ``report`` the
whole analysis of one policy. The command is ``python -m zoo.interpret`` (docs/interpreter.md).
"""

from sb3_advcomm.interpreter.decoder import (
    FitResult,
    MapScore,
    MessageDecoder,
    decode,
    fit_decoder,
    masked_bce,
    mean_average_precision,
    score,
)
from sb3_advcomm.interpreter.figures import picture_steps, plot_decoded_sequence
from sb3_advcomm.interpreter.report import InterpretResult, interpret, markdown_report, update_report
from sb3_advcomm.interpreter.samples import (
    KEEP_PROB,
    SOURCES,
    TARGETS,
    MessageSamples,
    check_n_samples,
    check_source,
    check_target,
    collect_episode,
    collect_samples,
    split_samples,
    team_size,
)

__all__ = [
    "KEEP_PROB",
    "SOURCES",
    "TARGETS",
    "FitResult",
    "InterpretResult",
    "MapScore",
    "MessageDecoder",
    "MessageSamples",
    "check_n_samples",
    "check_source",
    "check_target",
    "collect_episode",
    "collect_samples",
    "decode",
    "fit_decoder",
    "interpret",
    "markdown_report",
    "masked_bce",
    "mean_average_precision",
    "picture_steps",
    "plot_decoded_sequence",
    "score",
    "split_samples",
    "team_size",
    "update_report",
]
