"""PSReg on ModelNet40 (RPM-Net/Predator protocol, 717 points; GeoTransformer's ModelNet model).

--config.data.root=/path/to/modelnet40_ply_hdf5_2048. ModelLoNet: evaluate with
--config.data.p_keep="(0.5, 0.5)" (trained on ModelNet only, as the paper). GeoTransformer's own
protocol: --config.data.protocol=geotransformer.
"""

from .common import modelnet_config


def get_config():
    return modelnet_config()
