"""(being written)"""


def register():
    pass


def unregister():
    pass
