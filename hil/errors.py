"""Exception types shared by the whole toolkit."""


class UserInputError(ValueError):
    """Bad input from the user: a config file, a CLI argument, a log file, a signal.

    The CLI turns it into a one-line message and exit code 2, before anything is started.
    The message must name what is wrong: the file and line, the key, the field or the frame.
    """
