"""placeholder, replaced below"""
def fuelmodel_command(sub) -> None:
    pass
