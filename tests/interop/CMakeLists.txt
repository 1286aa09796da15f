# Interoperability clients of `smart-client igtl` on the reference OpenIGTLink library (libopenigtlink-dev).
cmake_minimum_required(VERSION 3.13)
project(smarttrack_igtl_interop CXX)

find_package(OpenIGTLink REQUIRED)
include(${OpenIGTLink_USE_FILE})

# Our receiver: prints every message it gets, with the library's CRC verdict (see igtl_receiver.cxx).
add_executable(igtl_receiver igtl_receiver.cxx)
target_link_libraries(igtl_receiver OpenIGTLink)

# The library's own example client, built from where openigtlink-examples installs it (not copied here).
set(OPENIGTLINK_EXAMPLES_DIR /usr/share/doc/openigtlink-examples/examples CACHE PATH "openigtlink-examples sources")
if(EXISTS ${OPENIGTLINK_EXAMPLES_DIR}/Receiver/ReceiveClient.cxx)
  add_executable(ReceiveClient ${OPENIGTLINK_EXAMPLES_DIR}/Receiver/ReceiveClient.cxx)
  target_link_libraries(ReceiveClient OpenIGTLink)
endif()
