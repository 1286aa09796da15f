// A minimal OpenIGTLink receiver on the reference C++ library (OpenIGTLink 1.11, Debian's libopenigtlink-dev),
// for the interoperability test of `smart-client igtl` (tests/test_igtl_interop.py).
//
//   igtl_receiver HOST PORT N_MESSAGES
//
// Connects, receives N_MESSAGES messages (or until the server closes), and prints one line per message:
//   TRANSFORM <name> crc=<0|1> ts=<s> t=<x> <y> <z> r=<r11> <r21> <r31> <r12> <r22> <r32> <r13> <r23> <r33>
//   IMAGE <name> crc=<0|1> ts=<s> scalar=<type> dims=<i> <j> <k> spacing=<i> <j> <k> origin=<x> <y> <z>
//   STATUS <name> crc=<0|1> ts=<s> code=<c> subcode=<s> error=<name> text=<status string>
//   OTHER <type> <name>
// crc=1 when the library's Unpack(1) verified the body's CRC-64 and deserialized it.

#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <iostream>

#include "igtlClientSocket.h"
#include "igtlImageMessage.h"
#include "igtlMessageHeader.h"
#include "igtlStatusMessage.h"
#include "igtlTransformMessage.h"

namespace {

double Seconds(igtl::MessageBase* msg) {
  igtl::TimeStamp::Pointer ts = igtl::TimeStamp::New();
  msg->GetTimeStamp(ts);
  return ts->GetTimeStamp();
}

template <class M>
typename M::Pointer ReceiveBody(igtl::Socket* socket, igtl::MessageHeader* header, bool* crc_ok) {
  typename M::Pointer msg = M::New();
  msg->SetMessageHeader(header);
  msg->AllocatePack();
  socket->Receive(msg->GetPackBodyPointer(), msg->GetPackBodySize());
  *crc_ok = (msg->Unpack(1) & igtl::MessageHeader::UNPACK_BODY) != 0;
  return msg;
}

}  // namespace

int main(int argc, char* argv[]) {
  if (argc != 4) {
    std::cerr << "usage: igtl_receiver HOST PORT N_MESSAGES" << std::endl;
    return 2;
  }
  const int n_messages = std::atoi(argv[3]);
  igtl::ClientSocket::Pointer socket = igtl::ClientSocket::New();
  if (socket->ConnectToServer(argv[1], std::atoi(argv[2])) != 0) {
    std::cerr << "cannot connect to " << argv[1] << ":" << argv[2] << std::endl;
    return 1;
  }
  std::cout << "CONNECTED" << std::endl;
  igtl::MessageHeader::Pointer header = igtl::MessageHeader::New();
  for (int i = 0; i < n_messages; ++i) {
    header->InitPack();
    int r = socket->Receive(header->GetPackPointer(), header->GetPackSize());
    if (r != header->GetPackSize()) {
      std::cout << "CLOSED after " << i << " messages" << std::endl;
      return 0;
    }
    header->Unpack();
    const char* type = header->GetDeviceType();
    bool crc_ok = false;
    char line[1024];
    if (std::strcmp(type, "TRANSFORM") == 0) {
      igtl::TransformMessage::Pointer msg = ReceiveBody<igtl::TransformMessage>(socket, header, &crc_ok);
      igtl::Matrix4x4 m;
      msg->GetMatrix(m);
      std::snprintf(line, sizeof line, "TRANSFORM %s crc=%d ts=%.6f t=%.6f %.6f %.6f r=%g %g %g %g %g %g %g %g %g",
                    msg->GetDeviceName(), crc_ok, Seconds(msg), m[0][3], m[1][3], m[2][3], m[0][0], m[1][0],
                    m[2][0], m[0][1], m[1][1], m[2][1], m[0][2], m[1][2], m[2][2]);
    } else if (std::strcmp(type, "IMAGE") == 0) {
      igtl::ImageMessage::Pointer msg = ReceiveBody<igtl::ImageMessage>(socket, header, &crc_ok);
      int size[3];
      float spacing[3], origin[3];
      msg->GetDimensions(size);
      msg->GetSpacing(spacing);
      msg->GetOrigin(origin);
      std::snprintf(line, sizeof line, "IMAGE %s crc=%d ts=%.6f scalar=%d dims=%d %d %d spacing=%g %g %g "
                    "origin=%g %g %g", msg->GetDeviceName(), crc_ok, Seconds(msg), msg->GetScalarType(), size[0],
                    size[1], size[2], spacing[0], spacing[1], spacing[2], origin[0], origin[1], origin[2]);
    } else if (std::strcmp(type, "STATUS") == 0) {
      igtl::StatusMessage::Pointer msg = ReceiveBody<igtl::StatusMessage>(socket, header, &crc_ok);
      std::snprintf(line, sizeof line, "STATUS %s crc=%d ts=%.6f code=%d subcode=%lld error=%s text=%s",
                    msg->GetDeviceName(), crc_ok, Seconds(msg), msg->GetCode(),
                    static_cast<long long>(msg->GetSubCode()), msg->GetErrorName(), msg->GetStatusString());
    } else {
      socket->Skip(header->GetBodySizeToRead(), 0);
      std::snprintf(line, sizeof line, "OTHER %s %s", type, header->GetDeviceName());
    }
    std::cout << line << std::endl;
  }
  socket->CloseSocket();
  return 0;
}
