"""Units: stamps and times are integer nanoseconds; this is the one place that says how many make a second."""

#: nanoseconds per second, an int: for integer arithmetic on stamps (``divmod``, ``//``) and for
#: ``stamp / NS_PER_S`` (int / int: the correctly rounded quotient, also beyond 2**53 ns)
NS_PER_S = 1_000_000_000
#: the same as a float, where a stamp is converted first and then divided (``stamp / NS_PER_S_FLOAT``
#: is ``float(stamp) / 1e9``: the value the code has always computed there, bit for bit)
NS_PER_S_FLOAT = float(NS_PER_S)
