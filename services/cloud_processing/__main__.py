from services.cloud_processing.config import CloudProcessingConfig
from services.cloud_processing.service import CloudProcessing
from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(service_main(CloudProcessing, CloudProcessingConfig))
