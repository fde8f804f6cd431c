from services.arm_controller.config import ArmControllerConfig
from services.arm_controller.service import ArmControllerService
from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(service_main(ArmControllerService, ArmControllerConfig))
