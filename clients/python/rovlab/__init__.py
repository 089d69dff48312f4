"""rovlab: the Python client of the rovlab experiment service.

    from rovlab import Client
    with Client("http://127.0.0.1:8080") as rov:
        exp = rov.paper()
        rov.wait(exp.run_ids)
        print(rov.table(exp.id, units="paper"))

The generated gRPC stubs are `rovlab.v1.rovlab_pb2` and `rovlab.v1.rovlab_pb2_grpc` (built from
the repository's proto/ when the package is installed).
"""

from .client import Client, Progress, RovlabError, Submitted

__all__ = ["Client", "Progress", "RovlabError", "Submitted"]
