"""Reports → estimates: a team's stops and bearing (``team``), the crossed fix (``fix``), the operation's
estimate (``operation``) and the termination rule's interval (``termination``)."""
