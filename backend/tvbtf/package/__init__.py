"""TV-BTF packages: reading and writing them (io), the reference decoder that defines their
appearance (decode), and Bonn UBO2014 .btf export and import (interop). The pure format code
they stand on is tvbtf.format."""
