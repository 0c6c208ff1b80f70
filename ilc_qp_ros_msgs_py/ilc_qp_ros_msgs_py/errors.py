"""The one exception type of the topic contract."""


class ContractError(ValueError):
    """A message does not follow the ilc_qp_ros topic contract.

    Raised by every ``decode_*`` function; the message text says what is wrong
    (which field, what was expected, what arrived), so a node can log it as is.
    """
